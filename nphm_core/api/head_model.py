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
import io
import json
import logging
import zipfile
from pathlib import Path

import numpy as np
import pydantic
import torch
import trimesh

from nphm_core.api.model_card import model_card
from nphm_core.api.observations import Observation, as_scan, sample_points
from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.evaluation.fit_neural import fit_expression, fit_identity, fit_jointly
from nphm_core.frontend.alignment import align_landmarks
from nphm_core.frontend.backproject import check_units
from nphm_core.frontend.config import RigidAlignParams
from nphm_core.frontend.landmarks.calibration import LandmarkCalibration
from nphm_core.frontend.scan_landmarks import ScanLandmarks, scan_landmarks
from nphm_core.frontend.steps import canonical_landmarks, read_landmark_calibration
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.geometry.similarity import Similarity
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT, MM_PER_UNIT
from nphm_core.models.anchors import AnchorLayout
from nphm_core.models.config import ExpressionModelParams, IdentityModelParams
from nphm_core.models.expression_network import ExpressionNetwork, invert_deformation
from nphm_core.models.identity_model import load_identity_model, sample_codes, sdf_function
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.models.marching import extract_mesh
from nphm_core.models.train_expression import load_expression_model
from nphm_core.models.training import TrainingError
from nphm_core.pipeline.atomic import write_bytes, write_json, write_torch
from nphm_core.pipeline.errors import ParamsError, ScanError, one_line
from nphm_core.pipeline.layout import Layout
from nphm_core.pipeline.provenance import provenance
from nphm_core.pipeline.untrusted_files import read_regular_file
from nphm_core.scans.scan_io import Scan

logger = logging.getLogger(__name__)

FORMAT = "nphm-head-model/1"

MAX_RESOLUTION = 1024
"""The finest marching-cubes lattice a mesh is asked for: 1024^3 is ~1e9 points, hours of
network evaluations on a CPU and a ~4 GB float32 grid; beyond, a typo allocates what no
machine has (100000 would be ~4 PB) before it could fail."""

MAX_COUNT = 10_000
"""The most heads one call samples or interpolates: each is a marched mesh (seconds each)."""

MAX_BOUND = 4.0
"""The largest |coordinate| of a model's bounding box, canonical NPHM units (1 m from the
canonical origin at 250 mm per unit, four head widths): a box far larger marches a head
into a few cells."""


def check_resolution(resolution: int) -> int:
    if not 2 <= int(resolution) <= MAX_RESOLUTION:
        raise ParamsError(f"resolution must be 2 to {MAX_RESOLUTION} lattice points per axis, got {resolution}")
    return int(resolution)


def check_count(count: int, name: str) -> int:
    if not 1 <= int(count) <= MAX_COUNT:
        raise ParamsError(f"{name} must be 1 to {MAX_COUNT:,} heads, got {count}")
    return int(count)


def check_bounds(bounds: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """``bounds`` as (2, 3) [lower, upper], finite, within :data:`MAX_BOUND`, holding every
    anchor (the template's face); ValueError otherwise."""
    if bounds.shape != (2, 3) or not np.isfinite(bounds).all():
        raise ValueError(f"bounds must be finite [[x, y, z], [x, y, z]], got shape {bounds.shape}")
    if np.abs(bounds).max() > MAX_BOUND:
        raise ValueError(f"bounds reach {np.abs(bounds).max():g} canonical units, beyond the {MAX_BOUND:g} a head fits in")
    inside = np.all((anchors >= bounds[0]) & (anchors <= bounds[1]), axis=1)
    if not inside.all():
        raise ValueError(f"bounds {bounds.tolist()} leave out {int((~inside).sum())} of the template's {len(anchors)} anchors")
    return bounds
"""``model.json``'s format tag; :meth:`HeadModel.load` refuses others."""

SHIPPED_MODEL = Path("models") / "nphm"
"""Where a project keeps the trained model folder it ships (``make repro-ict`` writes it)."""

MAX_CARD_BYTES = 64 << 20
"""The largest ``model.json`` a model folder may have (the ICT protocol's is well under 1 MB)."""

MAX_WEIGHTS_BYTES = 4 << 30
"""The largest ``weights.pt`` (the paper-sized networks are ~15 MB)."""

MAX_ANCHORS_BYTES = 64 << 20
"""The largest ``anchors.npz``."""


def _read_model_file(path: Path, limit: int) -> bytes:
    """A model folder's file, refused in one line unless it is a regular file within ``limit``."""
    try:
        return read_regular_file(path, limit)
    except FileNotFoundError:
        raise ParamsError(f"{path}: missing from the model folder") from None
    except (OSError, ValueError) as error:
        raise ParamsError(f"{path}: {one_line(error, 200)}; refused") from None


def _check_weights(weights: object, subjects: list[str], code_dim: int, description: dict) -> None:
    """Raise ValueError (or KeyError) unless the weights, codes and card of a model folder agree:
    a dict of state dicts and finite tensors, one (code_dim)-code per unique subject and one
    expression code per listed scan."""
    if not isinstance(weights, dict) or not isinstance(weights.get("identity"), dict):
        raise ValueError(f"weights.pt holds {type(weights).__name__}, not the identity's state dict and codes")
    if len(set(subjects)) != len(subjects):
        raise ValueError("identity.subjects names a subject twice")
    expected = {"identity_codes": (len(subjects), code_dim)}
    if "expression" in description:
        scans = description["expression"].get("scans")
        if not isinstance(scans, list):
            raise ValueError("expression.scans must list the expression codes' scans")
        dim = int(description["expression"]["network"].get("expression_dim", -1))
        expected["expression_codes"] = (len(scans), dim)
    for name, shape in expected.items():
        codes = weights.get(name)
        if not isinstance(codes, torch.Tensor) or tuple(codes.shape) != shape:
            found = tuple(codes.shape) if isinstance(codes, torch.Tensor) else type(codes).__name__
            raise ValueError(f"weights.pt's {name} is {found}, the card asks for {shape}")
    tensors = [*expected, *(f"identity.{key}" for key in weights["identity"])]
    tensors += [f"expression.{key}" for key in weights.get("expression", {})] if "expression" in description else []
    for name in tensors:
        part, _, key = name.partition(".")
        tensor = weights[part][key] if key else weights[part]
        if not isinstance(tensor, torch.Tensor) or not torch.isfinite(tensor).all():
            raise ValueError(f"weights.pt's {name} is not a finite tensor")

COARSEST_LATTICE = 17
"""Marching cubes start on a lattice of at least this many points per axis."""


@dataclasses.dataclass
class FitResult:
    """What :meth:`HeadModel.fit` found for one person.

    Attributes:
        identity: (D,) the identity code.
        expressions: one (d,) expression code per fitted observation (None for the
            first, whose surface is the identity's; ``mode="identity"`` fits the first alone).
        meshes: the fitted surface of each observation, canonical frame, NPHM units.
        residual_mm: per observation, each observed point's distance to its fitted mesh
            (mm at the template's scale: canonical frame x 250).
        similarity: raw -> canonical (``x' = s R x + t``) used for the observations.
        landmarks: (68, 3) the first observation's landmarks the similarity was fitted to
            (given, or found on its mesh), its frame and units; None with a given similarity.
        units: the observations' units, as given or (``units="auto"``) as estimated.
    """

    identity: torch.Tensor
    expressions: list[torch.Tensor | None]
    meshes: list[trimesh.Trimesh]
    residual_mm: list[np.ndarray]
    similarity: Similarity
    landmarks: np.ndarray | None = None
    units: str = "mm"

    def to_json(self) -> dict:
        return {
            "identity": self.identity.tolist(),
            "expressions": [None if e is None else e.tolist() for e in self.expressions],
            "residual_mm_median": [float(np.median(r)) for r in self.residual_mm],
            "residual_mm_p95": [float(np.percentile(r, 95)) for r in self.residual_mm],
            "similarity": self.similarity.to_json(),
            "landmarks": None if self.landmarks is None else np.where(np.isnan(self.landmarks), None, self.landmarks).tolist(),
            "units": self.units,
        }


# What HeadModel.fit fits: see its ``mode``.
FIT_MODES = ("identity", "sequential", "joint")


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
        landmark_calibration: the detector's offsets from the template's landmarks that the
            pipeline's landmarks stage measured (found landmarks are moved by them), or None.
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
        landmark_calibration: LandmarkCalibration | None = None,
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
        self.landmark_calibration = landmark_calibration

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
            shipped = layout.root / SHIPPED_MODEL
            hint = f"; or use the trained model that ships in {shipped} (--model-dir {SHIPPED_MODEL})" if (shipped / "model.json").exists() else ""
            raise ParamsError(f"{path}: no trained {model} identity model ({error}); `dvc repro {stage}` makes it{hint}") from None
        try:
            expression = load_expression_model(layout, model)
        except TrainingError as error:
            logger.warning("%s: identity only, no expression model (%s)", path, error)
            expression = None
        card = _card_from_project(layout, model)
        landmarks = canonical_landmarks(layout) if layout.template_model().exists() else None
        calibration = read_landmark_calibration(layout) if layout.landmark_calibration().exists() else None
        return cls(
            identity.network, identity.codes, identity.subjects, identity.bounds,
            expression.network if expression else None, expression.codes if expression else None,
            expression.scans if expression else None, card, landmarks, calibration,
        )  # fmt: skip

    @classmethod
    def load(cls, folder: Path | str) -> HeadModel:
        """A model folder written by :meth:`save`, on any machine (no project needed).

        Raises:
            ParamsError: no model folder there, one of another format, a file that is not a
                regular file of a plausible size (a FIFO, a device), weights that are not
                plain tensors (refused before anything in them runs), or weights, codes and
                card that do not agree (one line each).
        """
        folder = Path(folder)
        if not (folder / "model.json").exists():
            raise ParamsError(
                f"{folder}: no model folder (no model.json); `python -m tools.head_model save <folder>` makes one "
                "from a trained project (HeadModel.from_project loads a project's model directly)"
            )
        card_path = folder / "model.json"
        try:
            description = json.loads(_read_model_file(card_path, MAX_CARD_BYTES))
        except (ValueError, RecursionError) as error:  # RecursionError: JSON nested past Python's stack
            raise ParamsError(f"{card_path}: not a model card ({one_line(error, 200)})") from None
        if not isinstance(description, dict) or description.get("format") != FORMAT:
            found = description.get("format") if isinstance(description, dict) else type(description).__name__
            raise ParamsError(f"{card_path}: format {found!r}, expected {FORMAT!r}")
        weights_path = folder / "weights.pt"
        data = _read_model_file(weights_path, MAX_WEIGHTS_BYTES)
        try:
            weights = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        except Exception as error:  # noqa: BLE001 - torch raises many types for a damaged or refused file
            # torch's own message goes on to suggest switching the safe loader off: not advice to pass on
            raise ParamsError(
                f"{weights_path}: not a file of plain tensors; refused unread, nothing in it ran "
                f"({type(error).__name__})"
            ) from None
        anchors_path = folder / "anchors.npz"
        try:
            anchors = AnchorLayout.load(io.BytesIO(_read_model_file(anchors_path, MAX_ANCHORS_BYTES)))
        except ValueError as error:
            raise ParamsError(f"{anchors_path}: not a readable anchor layout ({one_line(str(error).split(': ', 1)[-1], 200)})") from None
        try:
            identity_config = IdentityModelParams.model_validate(description["identity"]["network"])
            subjects = [str(name) for name in description["identity"]["subjects"]]
            bounds = check_bounds(np.asarray(description["bounds"], dtype=np.float64), anchors.template_positions)
            identity = IdentityNetwork(identity_config, anchors, np.zeros((anchors.count, 3), np.float32))
            _check_weights(weights, subjects, identity.code_dim, description)
            identity.load_state_dict(weights["identity"])
            expression = None
            if "expression" in description:
                expression_config = ExpressionModelParams.model_validate(description["expression"]["network"])
                features = identity.identity_features(torch.zeros(1, identity.code_dim)).shape[1]
                if description["expression"]["identity_features"] != features:
                    raise ValueError(
                        f"expression.identity_features is {description['expression']['identity_features']!r}, "
                        f"but the identity network gives {features}"
                    )
                expression = ExpressionNetwork(expression_config, features)
                expression.load_state_dict(weights["expression"])
            landmarks = description.get("landmarks")
            if landmarks is not None and np.asarray(landmarks, dtype=np.float64).shape != (68, 3):
                raise ValueError(f"landmarks must be (68, 3) template points, got {np.asarray(landmarks).shape}")
            return cls(
                identity, weights["identity_codes"], subjects, bounds,
                expression, weights.get("expression_codes"), description.get("expression", {}).get("scans"),
                description.get("card"), landmarks,
                LandmarkCalibration.from_json(description["landmark_calibration"]) if "landmark_calibration" in description else None,
            )  # fmt: skip
        except KeyError as error:
            raise ParamsError(f"{folder}: the model folder has no {error}") from None
        except (OSError, TypeError, ValueError, RuntimeError, zipfile.BadZipFile, pydantic.ValidationError) as error:
            raise ParamsError(f"{folder}: not a usable model folder ({one_line(error, 300)})") from None

    def save(self, folder: Path | str) -> Path:
        """Write a model folder that :meth:`load` reads anywhere, without the pipeline's data:
        ``model.json`` (configs, bounds, code statistics, the model card), ``weights.pt``
        (network weights and training codes), ``anchors.npz`` and ``README.md`` (the card
        as Markdown, :func:`~nphm_core.api.model_card.model_card`)."""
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
        if self.landmark_calibration is not None:
            description["landmark_calibration"] = self.landmark_calibration.to_json()
        if self.expression is not None:
            weights.update(expression=self.expression.state_dict(), expression_codes=self.expression_codes)
            description["expression"] = {
                "network": self.expression.config.model_dump(mode="json"),
                "identity_features": self.expression.identity_feature_count,
                "scans": self.scans,
                "code_mean": self.expression_codes.mean(dim=0).tolist(),
                "code_std": self.expression_codes.std(dim=0).tolist(),
            }
        write_torch(folder / "weights.pt", weights)
        self.identity.layout.save(folder / "anchors.npz")
        write_json(folder / "model.json", description)
        shown = None if folder.is_absolute() else folder.as_posix()  # a relative path loads as written
        write_bytes(folder / "README.md", model_card(description, folder.name, shown).encode())
        return folder

    # codes ----------------------------------------------------------------------------------
    def sample_identity(self, count: int, seed: int = 0) -> torch.Tensor:
        """(count, D) identity codes from the training codes' Gaussian (as the training
        stage's sample previews draw them)."""
        return sample_codes(self.identity_codes, check_count(count, "count"), seed)

    def sample_expression(self, count: int, seed: int = 0) -> torch.Tensor:
        """(count, d) expression codes from the training codes' Gaussian."""
        self._expression_network()
        return sample_codes(self.expression_codes, check_count(count, "count"), seed)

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
        carried by the forward deformation when ``expression`` is given.

        Raises:
            ParamsError: ``resolution`` outside 2 .. :data:`MAX_RESOLUTION`.
        """
        fine, coarse = lattice_for(check_resolution(resolution))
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
    def similarity_from_landmarks(self, landmarks: np.ndarray, units: str = "mm", source: str = "observation") -> Similarity:
        """raw -> canonical similarity from an observation's (68, 3) iBUG landmarks (NaN
        rows: not seen), as ``rigid_align`` fits it; ScanError when its scale says the
        observation is not in ``units``."""
        if self.landmarks is None:
            raise ValueError("this model folder has no template landmarks to align to")
        landmarks = np.asarray(landmarks, dtype=np.float64)
        if landmarks.shape != (68, 3):
            raise ValueError(f"landmarks must be (68, 3) iBUG points, got {landmarks.shape}")
        fit, _ = align_landmarks(landmarks, self.landmarks, RigidAlignParams(), source)
        check_units(fit.transform.scale, units, source, setting="units=")
        return fit.transform

    def find_landmarks(self, observation: Observation, units: str = "mm", source: str = "observation") -> ScanLandmarks:
        """(68, 3) iBUG landmarks of a mesh or depth map found as the pipeline finds them
        on a scan (frontal render, MediaPipe, colourless retries, back-projection), in the
        observation's frame; ``units="auto"`` estimates its units from them.

        Raises:
            ScanError: a point cloud (nothing to render), or no face found (one line).
        """
        scan = as_scan(observation)
        if scan is None:
            raise ScanError(f"{source}: a point cloud has no surface to find landmarks on; give its landmarks or a similarity")
        return self._landmarks_on(scan, units, source)

    def _landmarks_on(self, scan: Scan, units: str, source: str) -> ScanLandmarks:
        """:meth:`find_landmarks` on a mesh :func:`as_scan` already gave."""
        if self.landmarks is None:
            raise ValueError("this model folder has no template landmarks to align to")
        return scan_landmarks(scan, units, self.landmarks, source, calibration=self.landmark_calibration)

    def fit(
        self,
        observations: Observation | list[Observation],
        *,
        landmarks: np.ndarray | None = None,
        similarity: Similarity | None = None,
        units: str = "mm",
        mode: str = "sequential",
        params: EvaluateFitParams | None = None,
        points: int = 5000,
        resolution: int = 128,
        seed: int = 0,
        refine_pose: bool = True,
        names: list[str] | None = None,
    ) -> FitResult:
        """Fit the model to one person's observations, the first of them the canonical
        (neutral) expression.

        Args:
            observations: one observation or a list (several scans of the person), each
                (N, 3) points (a point cloud), a mesh (``trimesh.Trimesh`` or ``Scan``) or a
                :class:`DepthMap`, all in one frame and unit.
            landmarks: (68, 3) iBUG landmarks of the first observation, in its frame and
                units: the similarity into the canonical frame is fitted to them.
            similarity: raw -> canonical, when known. With neither, a mesh or depth map
                finds its own landmarks (:meth:`find_landmarks`); a point cloud is taken
                to be canonical already.
            units: the observations' units (``um``, ``mm``, ``cm``, ``m``; ``auto`` when
                the landmarks are found here), checked against the similarity's scale.
            mode: ``identity`` (the first observation only), ``sequential`` (the
                identity on the first, then an expression code on each other; the
                evaluation's protocol) or ``joint`` (identity and every expression
                together, the reference's protocol for several scans).
            params: the fit's steps, rates and regularisers (default: ``evaluate.fit``'s;
                ``joint`` runs ``identity_steps``).
            points: most points fitted per observation (meshes: surface samples).
            resolution: of the fitted meshes.
            seed: of the samples and the fits' point subsets.
            refine_pose: correct the similarity's scale, rotation and translation with
                the identity code (``joint``: with all codes), so an observation whose
                landmarks misjudge its size or pose is still fitted at its size; the
                result's ``similarity`` is the corrected one. False keeps it as given or
                found.
            names: what errors call each observation (its file; default ``observation i``).

        Raises:
            ScanError: the observations cannot be in the declared units or frame, or no
                face is found on a mesh (one line).
        """
        items = observations if isinstance(observations, list) else [observations]
        if not items:
            raise ValueError("fit needs at least one observation")
        names = list(names) if names is not None else [f"observation {index}" for index in range(len(items))]
        if len(names) != len(items):
            raise ValueError(f"names: {len(names)} for {len(items)} observations")
        if units not in (*MM_PER_UNIT, "auto"):
            raise ValueError(f"units must be one of {', '.join(MM_PER_UNIT)} or auto, got {units!r}")
        if mode not in FIT_MODES:
            raise ValueError(f"mode must be one of {', '.join(FIT_MODES)}, got {mode!r}")
        if mode != "identity" and len(items) > 1 and self.expression is None:
            raise ValueError("this model has no expression model: fit with mode='identity'")
        found = None
        # Each fitted mesh is cleaned once (as_scan), for its landmarks and its points alike.
        items = items[:1] if mode == "identity" else items
        items = [as_scan(item) if isinstance(item, (Scan, trimesh.Trimesh)) else item for item in items]
        if similarity is None and landmarks is None:
            surface = items[0] if isinstance(items[0], Scan) else as_scan(items[0])  # a depth map triangulated here
            if surface is not None:
                found = self._landmarks_on(surface, units, names[0])
                landmarks, units = found.template_points, found.units
        if units == "auto":
            given = "a similarity" if similarity is not None else "landmarks" if landmarks is not None else None
            if given:
                raise ValueError(f"units='auto' estimates the units from landmarks found here, not from {given} given; declare the units")
            raise ValueError("units='auto' needs a mesh or depth map to find the landmarks on; declare the units")
        if similarity is None and landmarks is not None:
            similarity = self.similarity_from_landmarks(landmarks, units, names[0])
        # neither given nor found (a point cloud): the points are taken as canonical already
        taken_as_canonical = similarity is None
        similarity = similarity or Similarity(1.0, np.eye(3), np.zeros(3))
        samples = [sample_points(item, points, seed + index) for index, item in enumerate(items)]
        canonical = [similarity.apply(sample).astype(np.float32) for sample in samples]
        for index, cloud in enumerate(canonical):
            self._check_extent(cloud, names[index], units, taken_as_canonical)
        params = params or EvaluateFitParams()
        start = self.identity_codes.mean(dim=0)
        codes: list[torch.Tensor | None] = [None]
        if mode == "joint" and len(canonical) > 1:
            clouds = [torch.as_tensor(cloud) for cloud in canonical]
            initial = self.expression_codes.mean(dim=0)
            joint = fit_jointly(
                self.identity, self.expression, clouds[0], clouds[1:], start, initial, params, seed, refine_pose
            )
            identity = joint.identity
            codes += list(joint.expressions)
            similarity, canonical = _corrected(similarity, joint.pose, samples, canonical)
        else:
            fitted = fit_identity(self.identity, torch.as_tensor(canonical[0]), start, params, seed, refine_pose)
            identity = fitted.code
            similarity, canonical = _corrected(similarity, fitted.pose, samples, canonical)
            for cloud in canonical[1:]:
                initial = self.expression_codes.mean(dim=0)
                codes.append(
                    fit_expression(self.identity, identity, self.expression, torch.as_tensor(cloud), initial, params, seed).code
                )
        neutral = self.mesh(identity, None, resolution)
        meshes = [neutral if code is None else self.pose(neutral, identity, code) for code in codes]
        residual = [
            closest_points(MeshRaycaster(mesh.vertices, np.asarray(mesh.faces)), cloud.astype(np.float64))[1] * MM_PER_CANONICAL_UNIT
            for mesh, cloud in zip(meshes, canonical)
        ]
        return FitResult(identity, codes, meshes, residual, similarity, landmarks, units)

    def _check_extent(self, points: np.ndarray, source: str, units: str, taken_as_canonical: bool = False) -> None:
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 10:
            raise ScanError(f"{source}: expected (N, 3) points with N >= 10, got {points.shape}")
        if not np.isfinite(points).all():
            raise ScanError(f"{source}: has NaN or infinite coordinates")
        extent = float(np.linalg.norm(np.ptp(points, axis=0)))
        head = float(np.linalg.norm(self.bounds[1] - self.bounds[0]))
        low, high = HEAD_EXTENT
        if not low * head <= extent <= high * head:
            why = (
                "without landmarks or a similarity its points are taken to be in the canonical frame already, and they are not"
                if taken_as_canonical
                else f"its frame or units ({units}) cannot be right"
            )
            raise ScanError(
                f"{source}: spans {extent:.3g} NPHM units in the canonical frame where a head spans about {head:.2g}: "
                f"{why}; give its landmarks or similarity"
            )

    def _expression_network(self) -> ExpressionNetwork:
        if self.expression is None:
            raise ValueError("this model has no expression model")
        return self.expression

    def _features(self, identity: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.identity.identity_features(identity.float()[None])


def _corrected(
    similarity: Similarity, pose: Similarity | None, samples: list[np.ndarray], canonical: list[np.ndarray]
) -> tuple[Similarity, list[np.ndarray]]:
    """The raw -> canonical similarity followed by a fitted pose correction, and the
    observations' samples in it (as given without a correction)."""
    if pose is None:
        return similarity, canonical
    similarity = similarity.then(pose)
    return similarity, [similarity.apply(sample).astype(np.float32) for sample in samples]


def _card_from_project(layout: Layout, model: str) -> dict:
    """What a model folder says of its origin: the params the stages ran with, the code
    version and the machine (:func:`~nphm_core.pipeline.provenance.provenance`), the training
    metrics and the evaluation's (``metrics/evaluate.json``; None before ``evaluate`` ran)."""

    def read(path: Path):
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    params = layout.root / "params.yaml"
    origin = provenance(layout.root, params, torch.get_num_threads())
    return {
        "model": model,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "code_version": origin["commit"],
        "provenance": origin,
        "params": params.read_text() if params.exists() else None,
        "identity_training": read(layout.metrics(layout.training_stage("identity", model))),
        "expression_training": read(layout.metrics(layout.training_stage("expression", model))),
        "data": read(layout.ground_truth_source()),
        "evaluation": read(layout.metrics("evaluate")),
    }
