"""Params of the models: SDF sampling, the identity and expression networks, their training, the PCA baselines."""

from __future__ import annotations

import pydantic
from pydantic import Field

from nphm_core.pipeline.params import NOT_A_RESULT, OUTSIDE_RUN, Section


class SampleSdfParams(Section):
    """Identity and expression supervision sampled per training subject."""

    canonical_expression: str | int = Field(
        "neutral_open",
        description="Expression whose scan defines the identity (paper: open-mouth neutral): its name, or its "
        "position among each subject's expression folders in sorted order (0: the first; 000 in the NPHM release).",
    )

    @pydantic.field_validator("canonical_expression")
    @classmethod
    def _position_or_name(cls, value: str | int) -> str | int:
        if isinstance(value, int) and value < 0:
            raise ValueError("a position counts from 0")
        if isinstance(value, str) and not value:
            raise ValueError("an empty name")
        return value
    face_points: int = Field(
        100000,
        ge=100,
        le=100_000_000,
        description="Surface points with normals on the face region of the canonical scan.",
    )
    non_face_points: int = Field(
        25000, ge=100, le=100_000_000, description="Surface points with normals elsewhere on the canonical scan."
    )
    face_distance_mm: float = Field(
        10.0,
        gt=0.0,
        le=200.0,
        description="A scan point within this distance of the registration's face region counts as face, mm.",
    )
    pairs_per_scan: int = Field(
        20000,
        ge=100,
        le=100_000_000,
        description="(neutral, posed) point pairs per expression scan, half sampled on each registration.",
    )
    normal_offsets: list[float] = Field(
        default_factory=lambda: [0.01, 0.002],
        min_length=1,
        description="Stds of the offsets along the normal of the pair points, NPHM units (half the pairs each).",
    )
    held_back_share: float = Field(
        0.1, ge=0.0, lt=0.9, description="Share of each scan's pairs kept out of training for the expression metric."
    )
    posed_face_points: int = Field(
        20000,
        ge=100,
        le=100_000_000,
        description="Surface points with normals on the face region of every registered expression's scan "
        "(the posed-space supervision of the backward-deformation baseline).",
    )
    posed_non_face_points: int = Field(
        5000,
        ge=100,
        le=100_000_000,
        description="Surface points with normals elsewhere on every registered expression's scan.",
    )


class IdentityModelParams(Section):
    """Architecture of an identity SDF network (paper sec. 4.1; NPM is anchors: 1).

    The defaults are the small sizes ``make repro`` trains on 2 cores; the paper's are
    :data:`PAPER_IDENTITY`. The network reads this section as it is.
    """

    anchors: int = Field(
        39, ge=1, le=400, description="K local anchors (1: NPM, the global member alone; otherwise >= 3)."
    )
    symmetric: bool = Field(
        True, description="Mirror pairs share one member MLP (the second sees mirrored coordinates)."
    )
    face_density: float = Field(
        1.5, ge=1.0, le=10.0, description="How much denser anchors are on the face than elsewhere."
    )
    global_dim: int = Field(32, ge=1, le=4096, description="Size of the global code z_glob (paper: 64).")
    local_dim: int = Field(16, ge=1, le=4096, description="Size of each member's local code z_k (paper: 32).")
    hidden: int = Field(64, ge=4, le=4096, description="Width of each member MLP's hidden layers (paper: 200).")
    layers: int = Field(4, ge=2, le=16, description="Hidden layers of each member MLP (Linear + Softplus each).")
    skip_layer: int = Field(
        2, ge=1, le=15, description="Hidden layer whose input is [activations, member input] (below layers)."
    )
    pos_hidden: int = Field(
        64, ge=4, le=4096, description="Width of MLP_pos's two hidden layers (anchor positions from z_glob; paper: 256)."
    )
    blend_scale: float = Field(
        0.01, gt=0.0, le=10.0, description="Blend weight exp(-d^2 / blend_scale), d in NPHM units."
    )
    global_distance_sq: float = Field(
        0.2,
        gt=0.0,
        le=100.0,
        description="The global member's constant squared distance: it takes over only far from every anchor.",
    )
    sparse_threshold: float = Field(
        1e-5,
        ge=0.0,
        lt=0.5,
        description="Members whose blend weight at a point is below this are not evaluated there "
        "(below 1 / (2 (K + 1)), so the largest weight always passes).",
    )
    softplus_beta: float = Field(100.0, gt=0.0, description="Sharpness of the Softplus activations.")
    init_radius: float = Field(
        0.35, gt=0.0, description="Radius (NPHM units) of the sphere the network approximates at init."
    )
    init_centre: tuple[float, float, float] = Field(
        (0.0, 0.0, -0.1), description="Centre of that sphere, canonical frame, NPHM units (x must be 0)."
    )

    @pydantic.model_validator(mode="after")
    def _check(self) -> IdentityModelParams:
        if self.anchors == 2:
            raise ValueError("anchors must be 1 (NPM) or at least 3")
        if self.skip_layer >= self.layers:
            raise ValueError("skip_layer must be below layers")
        if self.init_centre[0] != 0.0:
            raise ValueError("init_centre must lie on the symmetry plane (x = 0)")
        return self


class ExpressionModelParams(Section):
    """Architecture of the forward deformation network (paper sec. 4.2).

    The defaults are the small sizes ``make repro`` trains on 2 cores; the paper's are
    :data:`PAPER_EXPRESSION`. The network reads this section as it is.
    """

    expression_dim: int = Field(32, ge=1, le=4096, description="Size of each scan's expression code z_ex (paper: 200).")
    identity_dim: int = Field(
        16, ge=1, le=4096, description="Size of the compressed identity W [z_id, anchors] (paper: 32)."
    )
    hidden: int = Field(128, ge=4, le=8192, description="Width of the deformation MLP (paper: 512).")
    layers: int = Field(4, ge=2, le=16, description="Hidden layers of the deformation MLP (paper: 6).")
    skip_layer: int = Field(
        2, ge=1, le=15, description="Hidden layer that re-reads the input, below layers (paper: 3)."
    )
    softplus_beta: float = Field(100.0, gt=0.0, description="Sharpness of the Softplus activations.")

    @pydantic.model_validator(mode="after")
    def _check(self) -> ExpressionModelParams:
        if self.skip_layer >= self.layers:
            raise ValueError("skip_layer must be below layers")
        return self

    @property
    def input_dim(self) -> int:
        """Width of the MLP input [x (3), z_ex, z_id_hat]."""
        return 3 + self.expression_dim + self.identity_dim


PAPER_IDENTITY = {"global_dim": 64, "local_dim": 32, "hidden": 200, "layers": 4, "skip_layer": 2, "pos_hidden": 256}
"""The paper's identity network sizes where the defaults are smaller (the one place the
two are set side by side): ``IdentityModelParams(**PAPER_IDENTITY)``."""

PAPER_EXPRESSION = {"expression_dim": 200, "identity_dim": 32, "hidden": 512, "layers": 6, "skip_layer": 3}
"""The paper's expression network sizes: ``ExpressionModelParams(**PAPER_EXPRESSION)``."""


class ModelParams(Section):
    """One neural head model (the ``nphm`` section): its identity and expression networks."""

    identity: IdentityModelParams = Field(default_factory=IdentityModelParams, description="Identity SDF network.")
    expression: ExpressionModelParams = Field(
        default_factory=ExpressionModelParams, description="Expression deformation network."
    )


def _npm_identity() -> IdentityModelParams:
    return IdentityModelParams(anchors=1, symmetric=False, global_dim=64, hidden=256)


class NpmModelParams(ModelParams):
    """The NPM baseline (the ``npm`` section): one global identity MLP (anchors: 1), wider."""

    identity: IdentityModelParams = Field(
        default_factory=_npm_identity, description="Identity SDF network (the global member alone)."
    )


MODEL_SECTIONS: dict[str, type[ModelParams]] = {"nphm": ModelParams, "npm": NpmModelParams}
"""The neural head models with an identity network of their own, each read from the params
section of its name."""


class BackwardModelParams(Section):
    """The ImFace-style baseline (the ``imface`` section): a backward deformation from the
    posed to the canonical space into the NPM model's identity SDF (``BACKWARD_IDENTITY``)."""

    expression: ExpressionModelParams = Field(
        default_factory=ExpressionModelParams,
        description="Backward deformation network (the forward one's MLP, reading posed points).",
    )


BACKWARD_MODELS: dict[str, str] = {"imface": "npm"}
"""Backward-deformation models -> the model whose trained identity network they deform into.
ImFace's identity is one global SDF conditioned on a code, which is what NPM trains on the
same canonical samples; sharing it makes NPM against ImFace-style the forward against
backward deformation with everything else equal."""

EXPRESSION_MODEL_SECTIONS: dict[str, type[Section]] = {**MODEL_SECTIONS, "imface": BackwardModelParams}
"""Every model with an expression network, each read from the params section of its name."""


def deformation_direction(model: str) -> str:
    """``backward`` for a backward-deformation model, else ``forward``."""
    return "backward" if model in BACKWARD_MODELS else "forward"


def identity_model_name(model: str) -> str:
    """The model whose identity network ``model`` uses (itself, or the one a backward model deforms into)."""
    return BACKWARD_MODELS.get(model, model)


class IdentityLossWeights(Section):
    surface: float = Field(2.0, ge=0.0, description="|SDF| on surface points.")
    normals: float = Field(0.3, ge=0.0, description="1 - cos(SDF gradient, scan normal) on surface points.")
    eikonal: float = Field(0.1, ge=0.0, description="(|gradient| - 1)^2 on surface, near and space points.")
    off_surface: float = Field(0.01, ge=0.0, description="exp(-off_surface_alpha |SDF|) on space points.")
    anchors: float = Field(7.5, ge=0.0, description="Squared error of predicted anchors against the registration's.")
    symmetry: float = Field(0.01, ge=0.0, description="Squared difference of the local codes of mirror partners.")
    code: float = Field(0.01, ge=0.0, description="Squared norm of each subject's code.")


class OptimiserParams(Section):
    steps: int = Field(
        600,
        ge=1,
        le=10_000_000,
        description="Optimisation steps (one batch of subjects or scans each); raising it continues from the last checkpoint.",
        json_schema_extra=OUTSIDE_RUN,
    )
    learning_rate: float = Field(5e-4, gt=0.0, le=1.0, description="AdamW learning rate of the network weights.")
    weight_decay: float = Field(0.01, ge=0.0, le=1.0, description="AdamW weight decay of the network weights.")
    code_learning_rate: float = Field(1e-3, gt=0.0, le=1.0, description="SparseAdam learning rate of the latent codes.")
    halve_every: int = Field(300, ge=1, description="Both learning rates halve every this many steps.")
    grad_clip: float = Field(0.1, gt=0.0, description="Max gradient norm of the network weights.")
    code_init_std: float = Field(0.1, gt=0.0, description="Codes start ~ N(0, code_init_std / sqrt(code size)).")
    code_max_norm: float = Field(1.0, gt=0.0, description="Codes are projected to this norm after each step.")
    checkpoint_every: int = Field(
        100,
        ge=1,
        description="Steps between checkpoints (a killed run resumes from the last).",
        json_schema_extra=NOT_A_RESULT,
    )
    log_every: int = Field(
        10, ge=1, description="Steps between logged loss values (DVCLive).", json_schema_extra=NOT_A_RESULT
    )
    processes: int = Field(
        1,
        ge=1,
        le=512,
        description="torchrun processes (DDP: gloo on CPU, NCCL on GPU); the global batch is split among them.",
    )


class TrainIdentityParams(Section):
    """Auto-decoder training of an identity network and per-subject codes."""

    optimiser: OptimiserParams = Field(
        default_factory=OptimiserParams, description="Schedule, optimisers and checkpoints."
    )
    batch_subjects: int = Field(
        4, ge=1, le=4096, description="Subjects per step (global batch; divisible by processes)."
    )
    face_points: int = Field(500, ge=1, description="Face surface points per subject per step.")
    non_face_points: int = Field(150, ge=1, description="Non-face surface points per subject per step.")
    space_points: int = Field(
        150, ge=1, description="Uniform points in the bounding box per subject per step (eikonal, off-surface)."
    )
    near_std: float = Field(
        0.01, gt=0.0, description="Near-surface points = surface points + N(0, near_std), NPHM units."
    )
    off_surface_alpha: float = Field(10.0, gt=0.0, description="Sharpness of the off-surface term exp(-alpha |SDF|).")
    weights: IdentityLossWeights = Field(
        default_factory=IdentityLossWeights, description="Loss weights (reference values)."
    )
    mesh_resolution: int = Field(
        129,
        ge=9,
        le=1025,
        description="Marching-cubes lattice points per axis for reconstructions and metrics.",
        json_schema_extra=OUTSIDE_RUN,
    )
    metric_points: int = Field(
        50000, ge=1000, description="Points sampled on each surface for the Chamfer metric.", json_schema_extra=OUTSIDE_RUN
    )
    previews: int = Field(
        4,
        ge=0,
        le=64,
        description="Training reconstructions and random samples rendered to PNG.",
        json_schema_extra=OUTSIDE_RUN,
    )


class BackwardTrainParams(Section):
    """The posed-space SDF term that trains a backward deformation besides the pairs."""

    surface_points: int = Field(
        500, ge=1, le=1_000_000, description="Posed scan surface points per scan per step."
    )
    surface_weight: float = Field(
        1.0, ge=0.0, description="Weight of |SDF_id(x + B(x))| at the posed scan's surface points."
    )


class TrainExpressionParams(Section):
    """Training of an expression network and per-scan codes, identity frozen."""

    optimiser: OptimiserParams = Field(
        default_factory=OptimiserParams, description="Schedule, optimisers and checkpoints."
    )
    batch_scans: int = Field(8, ge=1, le=4096, description="Scans per step (global batch; divisible by processes).")
    pairs: int = Field(1000, ge=1, description="Correspondence pairs per scan per step.")
    correspondence_weight: float = Field(100.0, ge=0.0, description="Weight of the squared correspondence error.")
    code_weight: float = Field(5e-5, ge=0.0, description="Weight of the squared norm of each expression code.")
    backward: BackwardTrainParams = Field(
        default_factory=BackwardTrainParams,
        description="Posed-space terms of a backward-deformation model (--model imface).",
    )


class TrainPcaParams(Section):
    """Global and local PCA baselines fitted to the training registrations."""

    identity_components: int = Field(100, ge=1, description="Identity components (capped at training subjects - 1).")
    expression_components: int = Field(100, ge=1, description="Expression components (capped at expression scans - 1).")
    local_components: int = Field(10, ge=1, description="Components per region of the local PCA.")
    coverage: float = Field(
        1e-3, gt=0.0, lt=1.0, description="A region covers the vertices where its blend weight is at least this."
    )
