"""A trained NPHM as a tool: load it, sample heads, mesh them, interpolate, transfer expressions.

    from nphm_core.api import HeadModel

    model = HeadModel.from_project(".")              # the pipeline's artifacts; HeadModel.load(folder) for a model folder
    identity = model.sample_identity(1, seed=0)[0]   # (D,) from the training codes' Gaussian
    smile = model.expression_codes[2]                # a training expression code
    mesh = model.mesh(identity, smile, resolution=128)
    mesh.export("head.ply")
    model.save("my_model/")                          # a folder that travels: HeadModel.load("my_model")

Every point and mesh is in the canonical frame, NPHM units (FLAME's metres x 4, +y up, +z
out of the face). Identity codes are ``[z_glob, z_1 .. z_K, z_0]`` as the identity
network takes them; expression codes are the deformation network's.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import subprocess
from pathlib import Path

import numpy as np
import torch
import trimesh

from nphm_core.core.atomic import atomic_path, write_json
from nphm_core.core.errors import ParamsError, ScanError
from nphm_core.core.layout import Layout
from nphm_core.core.morphable import LANDMARKS_USED, template_model
from nphm_core.core.render import Camera
from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.evaluation.fit_neural import fit_expression, fit_identity
from nphm_core.frontend.backproject import MM_PER_UNIT, check_units
from nphm_core.frontend.config import RigidAlignParams
from nphm_core.frontend.steps import landmark_weights
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.geometry.similarity import Similarity, robust_umeyama
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT, NPHM_UNITS_PER_METRE
from nphm_core.models.anchors import AnchorLayout
from nphm_core.models.config import ExpressionModelParams, IdentityModelParams
from nphm_core.models.expression_network import ExpressionNetwork, invert_deformation
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.models.marching import extract_mesh
from nphm_core.models.train_expression import load_expression_model
from nphm_core.models.train_identity import load_identity_model, sample_codes, sdf_function
from nphm_core.models.training import TrainingError

logger = logging.getLogger(__name__)

FORMAT = "nphm-head-model/1"
"""``model.json``'s format tag; :meth:`HeadModel.load` refuses others."""

COARSEST_LATTICE = 17
"""Marching cubes start on a lattice of at least this many points per axis."""


@dataclasses.dataclass
class FitResult:
    """What :meth:`HeadModel.fit` found for one person.

    Attributes:
        identity: (D,) the identity code.
        expressions: one (d,) expression code per observation (None where only the
            identity was fitted: the first observation, or all with ``expressions=False``).
        meshes: the fitted surface of each observation, canonical frame, NPHM units.
        residual_mm: per observation, each observed point's distance to its fitted mesh
            (mm at the template's scale: canonical frame x 250).
        similarity: raw -> canonical (``x' = s R x + t``) used for the observations.
    """

    identity: torch.Tensor
    expressions: list[torch.Tensor | None]
    meshes: list[trimesh.Trimesh]
    residual_mm: list[np.ndarray]
    similarity: Similarity

    def to_json(self) -> dict:
        return {
            "identity": self.identity.tolist(),
            "expressions": [None if e is None else e.tolist() for e in self.expressions],
            "residual_mm_median": [float(np.median(r)) for r in self.residual_mm],
            "similarity": self.similarity.to_json(),
        }


HEAD_EXTENT = (0.25, 3.0)
"""An observation's extent in the canonical frame, as a share of the model's box diagonal,
that a head (or a single view of its face) can have."""


def lattice_for(resolution: int) -> tuple[int, int]:
    """(fine, coarse) lattice sizes for a mesh of about ``resolution`` points per axis.

    Coarse to fine marching doubles the lattice: fine = (coarse - 1) * 2**k + 1. The finest
    such lattice of at least ``resolution`` points (coarse >= 17) is taken, so any
    resolution gets the fast path (64 -> 65 from 17, 100 -> 101 from 26, 256 -> 257 from 17);
    below 33 the lattice is dense, as asked.
    """
    if resolution < 2:
        raise ValueError(f"resolution must be at least 2, got {resolution}")
    if resolution <= COARSEST_LATTICE:
        return resolution, resolution
    best = None
    for levels in range(1, 12):
        step = 2**levels
        coarse = max(COARSEST_LATTICE, -(-(resolution - 1) // step) + 1)
        fine = (coarse - 1) * step + 1
        if best is None or fine < best[0] or (fine == best[0] and coarse < best[1]):
            best = (fine, coarse)
    if best[0] - resolution > max(2, resolution // 16):
        return resolution, resolution  # 18..32: no coarser lattice of 17 fits; dense is cheap there
    return best


class HeadModel:
    """A trained identity SDF and expression deformation, with their codes' Gaussians.

    Attributes:
        identity: the identity network (NPHM: local MLPs on facial anchors; NPM: one MLP).
        expression: the forward deformation network, or None for an identity-only model.
        identity_codes: (S, D) the training subjects' codes; ``subjects`` names them.
        expression_codes: (E, d) the training scans' codes; ``scans`` names them.
        bounds: (2, 3) the box meshes are extracted in, NPHM units.
        card: what the model was trained on and how (data, params, code version, metrics).
        landmarks: (68, 3) the template's iBUG-68 landmarks, canonical frame (what a
            similarity from an observation's landmarks aligns to), or None.
    """

    def __init__(
        self,
        identity: IdentityNetwork,
        identity_codes: torch.Tensor,
        subjects: list[str],
        bounds: np.ndarray,
        expression: ExpressionNetwork | None = None,
        expression_codes: torch.Tensor | None = None,
        scans: list[str] | None = None,
        card: dict | None = None,
        landmarks: np.ndarray | None = None,
    ):
        self.identity = identity.eval()
        self.identity_codes = identity_codes.detach().float()
        self.subjects = list(subjects)
        self.bounds = np.asarray(bounds, dtype=np.float32)
        self.expression = expression.eval() if expression is not None else None
        self.expression_codes = (
            expression_codes.detach().float() if expression_codes is not None else torch.zeros((0, 0))
        )
        self.scans = list(scans or [])
        self.card = dict(card or {})
        self.landmarks = None if landmarks is None else np.asarray(landmarks, dtype=np.float64)

    # loading and saving -------------------------------------------------------------------
    @classmethod
    def from_project(cls, root: Path | str, model: str = "nphm") -> HeadModel:
        """The model the pipeline trained in the project at ``root`` (``train_identity`` /
        ``train_expression`` done; an identity model alone loads with a warning).

        Args:
            root: the project root, or its ``data/`` folder.
            model: ``nphm`` or ``npm``.

        Raises:
            ParamsError: no trained identity model there (one line naming the stage that makes it).
        """
        path = Path(root)
        layout = Layout(path.parent if path.name == "data" else path)
        try:
            identity = load_identity_model(layout, model)
        except TrainingError as error:
            stage = layout.training_stage("identity", model)
            raise ParamsError(f"{path}: no trained {model} identity model ({error}); `dvc repro {stage}` makes it") from None
        try:
            expression = load_expression_model(layout, model)
        except TrainingError as error:
            logger.warning("%s: identity only, no expression model (%s)", path, error)
            expression = None
        card = _card_from_project(layout, model)
        template = template_model(layout) if layout.template_model().exists() else None
        landmarks = None if template is None else NPHM_UNITS_PER_METRE * template.landmarks(template.v_template)
        return cls(
            identity.network, identity.codes, identity.subjects, identity.bounds,
            expression.network if expression else None, expression.codes if expression else None,
            expression.scans if expression else None, card, landmarks,
        )  # fmt: skip

    @classmethod
    def load(cls, folder: Path | str) -> HeadModel:
        """A model folder written by :meth:`save`, on any machine (no project needed).

        Raises:
            ParamsError: no model folder there, or one of another format (one line).
        """
        folder = Path(folder)
        if not (folder / "model.json").exists():
            raise ParamsError(
                f"{folder}: no model folder (no model.json); `python -m stages.head_model save <folder>` makes one "
                "from a trained project (HeadModel.from_project loads a project's model directly)"
            )
        description = json.loads((folder / "model.json").read_text())
        if description.get("format") != FORMAT:
            raise ParamsError(f"{folder / 'model.json'}: format {description.get('format')!r}, expected {FORMAT!r}")
        weights = torch.load(folder / "weights.pt", map_location="cpu", weights_only=True)
        anchors = AnchorLayout.load(folder / "anchors.npz")
        identity_config = IdentityModelParams.model_validate(description["identity"]["network"])
        identity = IdentityNetwork(identity_config, anchors, np.zeros((anchors.count, 3), np.float32))
        identity.load_state_dict(weights["identity"])
        expression = None
        if "expression" in description:
            expression_config = ExpressionModelParams.model_validate(description["expression"]["network"])
            expression = ExpressionNetwork(expression_config, description["expression"]["identity_features"])
            expression.load_state_dict(weights["expression"])
        return cls(
            identity, weights["identity_codes"], description["identity"]["subjects"], np.asarray(description["bounds"]),
            expression, weights.get("expression_codes"), description.get("expression", {}).get("scans"),
            description.get("card"), description.get("landmarks"),
        )  # fmt: skip

    def save(self, folder: Path | str) -> Path:
        """Write a model folder that :meth:`load` reads anywhere, without the pipeline's data:
        ``model.json`` (configs, bounds, code statistics, the model card), ``weights.pt``
        (network weights and training codes), ``anchors.npz``."""
        folder = Path(folder)
        weights = {"identity": self.identity.state_dict(), "identity_codes": self.identity_codes}
        description = {
            "format": FORMAT,
            "frame": "canonical NPHM: FLAME metres x 4, +y up, +z out of the face",
            "bounds": self.bounds.tolist(),
            "identity": {
                "network": self.identity.config.model_dump(mode="json"),
                "subjects": self.subjects,
                "code_mean": self.identity_codes.mean(dim=0).tolist(),
                "code_std": self.identity_codes.std(dim=0).tolist(),
            },
            "card": self.card,
        }
        if self.landmarks is not None:
            description["landmarks"] = self.landmarks.tolist()
        if self.expression is not None:
            weights.update(expression=self.expression.state_dict(), expression_codes=self.expression_codes)
            description["expression"] = {
                "network": self.expression.config.model_dump(mode="json"),
                "identity_features": self.expression.identity_feature_count,
                "scans": self.scans,
                "code_mean": self.expression_codes.mean(dim=0).tolist(),
                "code_std": self.expression_codes.std(dim=0).tolist(),
            }
        with atomic_path(folder / "weights.pt") as tmp:
            torch.save(weights, tmp)
        self.identity.layout.save(folder / "anchors.npz")
        write_json(folder / "model.json", description)
        return folder

    # codes ----------------------------------------------------------------------------------
    def sample_identity(self, count: int, seed: int = 0) -> torch.Tensor:
        """(count, D) identity codes from the training codes' Gaussian (as the training
        stage's sample previews draw them)."""
        return sample_codes(self.identity_codes, count, seed)

    def sample_expression(self, count: int, seed: int = 0) -> torch.Tensor:
        """(count, d) expression codes from the training codes' Gaussian."""
        self._expression_network()
        return sample_codes(self.expression_codes, count, seed)

    @staticmethod
    def interpolate(a: torch.Tensor, b: torch.Tensor, t: float | np.ndarray) -> torch.Tensor:
        """Codes ``(1 - t) a + t b``; ``t`` a number or (T,) values, giving (D,) or (T, D)."""
        weights = torch.as_tensor(np.asarray(t, dtype=np.float32))
        if weights.ndim == 0:
            return (1 - weights) * a + weights * b
        return (1 - weights[:, None]) * a[None] + weights[:, None] * b[None]

    # surfaces -------------------------------------------------------------------------------
    def sdf(self, points: np.ndarray, identity: torch.Tensor, expression: torch.Tensor | None = None) -> np.ndarray:
        """(N,) signed distances (NPHM units) of (N, 3) canonical points to the head of
        ``identity``, posed by ``expression`` when given (through the inverse deformation)."""
        points = np.asarray(points, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {points.shape}")
        if expression is None:
            return sdf_function(self.identity, identity.float())(points)
        features = self._features(identity)
        observed = torch.as_tensor(points)[None]
        canonical = invert_deformation(self._expression_network(), observed, expression.float()[None], features)
        return sdf_function(self.identity, identity.float())(canonical[0].detach().numpy())

    def mesh(self, identity: torch.Tensor, expression: torch.Tensor | None = None, resolution: int = 128) -> trimesh.Trimesh:
        """The head's surface: marching cubes of the identity SDF, coarse to fine, at a
        lattice of at least ``resolution`` points per axis (:func:`lattice_for`), its vertices
        carried by the forward deformation when ``expression`` is given."""
        fine, coarse = lattice_for(resolution)
        extracted = extract_mesh(
            sdf_function(self.identity, identity.float()), self.bounds[0], self.bounds[1], fine, coarse_resolution=coarse
        )
        neutral = trimesh.Trimesh(vertices=np.asarray(extracted.vertices, dtype=np.float64), faces=extracted.faces, process=False)
        return neutral if expression is None else self.pose(neutral, identity, expression)

    def pose(self, neutral: trimesh.Trimesh, identity: torch.Tensor, expression: torch.Tensor) -> trimesh.Trimesh:
        """``neutral`` (the canonical mesh of ``identity``) carried by the forward deformation
        of ``expression``: one marching cubes serves every expression of a person."""
        if not len(neutral.vertices):
            return neutral
        with torch.no_grad():
            canonical = torch.as_tensor(neutral.vertices, dtype=torch.float32)[None]
            posed = self._expression_network().deform(canonical, expression.float()[None], self._features(identity))[0]
        return trimesh.Trimesh(vertices=posed.double().numpy(), faces=neutral.faces, process=False)

    def transfer(self, expression: torch.Tensor, onto: torch.Tensor, resolution: int = 128) -> trimesh.Trimesh:
        """Another person's expression on the head of ``onto``: the deformation takes the
        identity as a condition, so one expression code poses any identity its own way."""
        return self.mesh(onto, expression, resolution)

    # fitting ------------------------------------------------------------------------------
    @staticmethod
    def depth_points(depth: np.ndarray, camera: Camera) -> np.ndarray:
        """(N, 3) points of a depth map's valid pixels, in the frame ``camera`` maps from.

        Args:
            depth: (H, W) depth along the optical axis (0 or NaN where nothing was seen),
                in the units the points should have.
            camera: the depth camera: intrinsics K, and R, t with ``x_cam = R x + t``
                (identity R and zero t: the points stay in the camera frame).
        """
        depth = np.asarray(depth, dtype=np.float64)
        if depth.shape != (camera.height, camera.width):
            raise ValueError(f"depth is {depth.shape}, the camera's image is {(camera.height, camera.width)}")
        rows, cols = np.nonzero(np.nan_to_num(depth) > 0)
        rays = camera.pixel_rays(np.column_stack([cols, rows]).astype(np.float64))
        return camera.centre + rays * depth[rows, cols, None]


    def similarity_from_landmarks(self, landmarks: np.ndarray, units: str = "mm", source: str = "observation") -> Similarity:
        """raw -> canonical similarity from an observation's (68, 3) iBUG landmarks (NaN
        rows: not seen), as ``rigid_align`` fits it; ScanError when its scale says the
        observation is not in ``units``."""
        if self.landmarks is None:
            raise ValueError("this model folder has no template landmarks to align to")
        landmarks = np.asarray(landmarks, dtype=np.float64)
        params = RigidAlignParams()
        used = LANDMARKS_USED[np.isfinite(landmarks[LANDMARKS_USED]).all(axis=1)]
        if len(used) < params.min_inliers:
            raise ScanError(f"{source}: only {len(used)} usable landmarks (need {params.min_inliers})")
        fit = robust_umeyama(
            landmarks[used], self.landmarks[used], params.inlier_mm / MM_PER_CANONICAL_UNIT, params.iterations,
            params.min_inliers, landmark_weights(params.weights)[used],
        )  # fmt: skip
        check_units(fit.transform.scale, units, source)
        return fit.transform

    def fit(
        self,
        observations: np.ndarray | list[np.ndarray],
        *,
        landmarks: np.ndarray | None = None,
        similarity: Similarity | None = None,
        units: str = "mm",
        expressions: bool = True,
        params: EvaluateFitParams | None = None,
        resolution: int = 128,
        seed: int = 0,
    ) -> FitResult:
        """Fit the model to one person's observations (the evaluation's protocol): the
        identity to the first (the canonical expression), then, with ``expressions``, an
        expression code to each of the others.

        Args:
            observations: (N, 3) points (a point cloud, a depth map's points, a mesh's
                vertices or samples), or a list of them (several scans of the person).
            landmarks: (68, 3) iBUG landmarks of the first observation, in its frame and
                units: the similarity into the canonical frame is fitted to them.
            similarity: raw -> canonical, when known; neither: the points are canonical.
            units: the observations' units (``um``, ``mm``, ``cm``, ``m``), checked against
                the similarity's scale.
            expressions: fit an expression code to every observation after the first.
            params: the fit's steps, rates and regularisers (default: ``evaluate.fit``'s).
            resolution: of the fitted meshes.
            seed: of the fits' point subsets.

        Raises:
            ScanError: the observations cannot be in the declared units or frame (one line).
        """
        clouds = [np.asarray(o, dtype=np.float64) for o in (observations if isinstance(observations, list) else [observations])]
        if units not in MM_PER_UNIT:
            raise ValueError(f"units must be one of {', '.join(MM_PER_UNIT)}, got {units!r}")
        if similarity is None and landmarks is not None:
            similarity = self.similarity_from_landmarks(landmarks, units)
        similarity = similarity or Similarity(1.0, np.eye(3), np.zeros(3))
        canonical = [similarity.apply(cloud).astype(np.float32) for cloud in clouds]
        for index, points in enumerate(canonical):
            self._check_extent(points, f"observation {index}", units)
        params = params or EvaluateFitParams()
        identity = fit_identity(self.identity, torch.as_tensor(canonical[0]), self.identity_codes.mean(dim=0), params, seed).code
        codes: list[torch.Tensor | None] = [None]
        for points in canonical[1:]:
            if expressions and self.expression is not None:
                start = self.expression_codes.mean(dim=0)
                codes.append(fit_expression(self.identity, identity, self.expression, torch.as_tensor(points), start, params, seed).code)
            else:
                codes.append(None)
        neutral = self.mesh(identity, None, resolution)
        meshes = [neutral if code is None else self.pose(neutral, identity, code) for code in codes]
        residual = [
            closest_points(MeshRaycaster(mesh.vertices, np.asarray(mesh.faces)), points.astype(np.float64))[1] * MM_PER_CANONICAL_UNIT
            for mesh, points in zip(meshes, canonical)
        ]
        return FitResult(identity, codes, meshes, residual, similarity)

    def _check_extent(self, points: np.ndarray, source: str, units: str) -> None:
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 10:
            raise ScanError(f"{source}: expected (N, 3) points with N >= 10, got {points.shape}")
        if not np.isfinite(points).all():
            raise ScanError(f"{source}: has NaN or infinite coordinates")
        extent = float(np.linalg.norm(np.ptp(points, axis=0)))
        head = float(np.linalg.norm(self.bounds[1] - self.bounds[0]))
        low, high = HEAD_EXTENT
        if not low * head <= extent <= high * head:
            raise ScanError(
                f"{source}: spans {extent:.3g} NPHM units in the canonical frame where a head spans about {head:.2g}: "
                f"its frame or units ({units}) cannot be right; give its landmarks or similarity"
            )

    def _expression_network(self) -> ExpressionNetwork:
        if self.expression is None:
            raise ValueError("this model has no expression model")
        return self.expression

    def _features(self, identity: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.identity.identity_features(identity.float()[None])


def _card_from_project(layout: Layout, model: str) -> dict:
    """What a model folder says of its origin: the params the stages ran with, the code
    version, the training metrics."""

    def read(path: Path):
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=layout.root, capture_output=True, text=True, timeout=10
        ).stdout.strip()
    except OSError:
        commit = ""
    params = layout.root / "params.yaml"
    return {
        "model": model,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "code_version": commit or None,
        "params": params.read_text() if params.exists() else None,
        "identity_training": read(layout.metrics(layout.training_stage("identity", model))),
        "expression_training": read(layout.metrics(layout.training_stage("expression", model))),
        "data": read(layout.ground_truth_source()),
    }
