"""A trained NPHM as a tool: load it, sample heads, mesh them, interpolate, transfer expressions.

    from nphm_core.api import HeadModel

    model = HeadModel.load("data", "nphm")          # the pipeline's artifacts, or a model folder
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
from nphm_core.core.errors import ParamsError
from nphm_core.core.layout import Layout
from nphm_core.models.anchors import AnchorLayout
from nphm_core.models.config import ExpressionModelParams, IdentityModelParams
from nphm_core.models.expression_network import ExpressionNetwork, invert_deformation
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.models.marching import extract_mesh
from nphm_core.models.train_expression import load_expression_model
from nphm_core.models.train_identity import load_identity_model, sdf_function
from nphm_core.models.training import TrainingError

logger = logging.getLogger(__name__)

FORMAT = "nphm-head-model/1"
"""``model.json``'s format tag; :meth:`HeadModel.load` refuses others."""

COARSEST_LATTICE = 17
"""Marching cubes start on a lattice of at least this many points per axis."""


@dataclasses.dataclass(frozen=True)
class CodeDistribution:
    """A diagonal Gaussian fitted to training codes: mean and std, (D,) float32 each."""

    mean: torch.Tensor
    std: torch.Tensor

    @classmethod
    def of(cls, codes: torch.Tensor) -> CodeDistribution:
        std = codes.std(dim=0) if len(codes) > 1 else torch.zeros_like(codes[0])
        return cls(codes.mean(dim=0), std)

    def sample(self, count: int, seed: int) -> torch.Tensor:
        """(count, D) codes drawn from the Gaussian, the same for the same seed."""
        noise = torch.randn((count, len(self.mean)), generator=torch.Generator().manual_seed(seed))
        return self.mean + noise.to(self.mean) * self.std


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
        self.identity_distribution = CodeDistribution.of(self.identity_codes)
        self.expression_distribution = (
            CodeDistribution.of(self.expression_codes) if len(self.expression_codes) else None
        )

    # loading and saving -------------------------------------------------------------------
    @classmethod
    def load(cls, path: Path | str, model: str = "nphm") -> HeadModel:
        """A model folder written by :meth:`save`, or the pipeline's artifacts.

        Args:
            path: a model folder (holds ``model.json``), a project root or its ``data/``
                folder (``train_identity`` / ``train_expression`` done).
            model: which of the pipeline's models (``nphm`` or ``npm``) to take from a project.

        Raises:
            ParamsError: nothing loadable at ``path`` (one line: what is missing and which
                stage makes it).
        """
        path = Path(path)
        if (path / "model.json").exists():
            return cls._load_folder(path)
        root = path.parent if path.name == "data" else path
        layout = Layout(root)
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
        return cls(
            identity.network, identity.codes, identity.subjects, identity.bounds,
            expression.network if expression else None, expression.codes if expression else None,
            expression.scans if expression else None, card,
        )  # fmt: skip

    @classmethod
    def _load_folder(cls, folder: Path) -> HeadModel:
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
            description.get("card"),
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
                "code_mean": self.identity_distribution.mean.tolist(),
                "code_std": self.identity_distribution.std.tolist(),
            },
            "card": self.card,
        }
        if self.expression is not None:
            weights.update(expression=self.expression.state_dict(), expression_codes=self.expression_codes)
            description["expression"] = {
                "network": self.expression.config.model_dump(mode="json"),
                "identity_features": self.expression.identity_feature_count,
                "scans": self.scans,
                "code_mean": self.expression_distribution.mean.tolist(),
                "code_std": self.expression_distribution.std.tolist(),
            }
        with atomic_path(folder / "weights.pt") as tmp:
            torch.save(weights, tmp)
        self.identity.layout.save(folder / "anchors.npz")
        write_json(folder / "model.json", description)
        return folder

    # codes ----------------------------------------------------------------------------------
    def sample_identity(self, count: int, seed: int = 0) -> torch.Tensor:
        """(count, D) identity codes from the training codes' Gaussian."""
        return self.identity_distribution.sample(count, seed)

    def sample_expression(self, count: int, seed: int = 0) -> torch.Tensor:
        """(count, d) expression codes from the training codes' Gaussian."""
        if self.expression_distribution is None:
            raise ValueError("this model has no expression model")
        return self.expression_distribution.sample(count, seed)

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
        vertices = extracted.vertices
        if expression is not None and len(vertices):
            with torch.no_grad():
                canonical = torch.as_tensor(vertices, dtype=torch.float32)[None]
                vertices = self._expression_network().deform(canonical, expression.float()[None], self._features(identity))[0].numpy()
        return trimesh.Trimesh(vertices=np.asarray(vertices, dtype=np.float64), faces=extracted.faces, process=False)

    def transfer(self, expression: torch.Tensor, onto: torch.Tensor, resolution: int = 128) -> trimesh.Trimesh:
        """Another person's expression on the head of ``onto``: the deformation takes the
        identity as a condition, so one expression code poses any identity its own way."""
        return self.mesh(onto, expression, resolution)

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
