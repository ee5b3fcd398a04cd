"""Fitting every model to a single frontal depth map of each held-out scan, and the metrics
against the scan (stage ``evaluate``; paper sec. 5).

Per held-out subject: a frontal depth map of each aligned scan is cast in the canonical
frame and ``points`` of its valid pixels are the only input, with the scan's 68
back-projected landmarks for the mesh baselines. NPHM, NPM and the ImFace-style baseline
fit an identity code to the canonical (neutral) scan against |SDF|, then an expression code
per other scan with the identity kept (the ImFace-style posed mesh is marched from its
posed SDF, the others deform the identity mesh); Global PCA, Local PCA and the FLAME-format model are fitted per scan,
identity and expression jointly, to the same points and landmarks. Each reconstruction is
compared with the whole scan over ``metric_points`` samples per surface, in the head
(above the torso cut) and face regions of the subject's registration. A method that
fails on a scan (missing checkpoint, diverged fit, too few depth points) is recorded for
that scan and method; the others go on. Each scan also gets a page that shows its input,
every reconstruction and the scan in 3D (:mod:`~nphm_core.evaluation.scan_pages`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import logging
import time
import zlib
from pathlib import Path

import numpy as np
import torch

from nphm_core.evaluation.config import EvaluateFitParams, EvaluateParams
from nphm_core.evaluation.fit_linear import PointObservation, fit_linear_model
from nphm_core.evaluation.fit_neural import fit_backward_expression, fit_expression, fit_identity
from nphm_core.evaluation.scan_pages import scan_layer, write_scan_page
from nphm_core.frontend.steps import read_lifted
from nphm_core.geometry.surface_metrics import SurfaceSamples, sample_surface, surface_comparison
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.models.backward_deformation import reconstruct_posed
from nphm_core.models.config import BACKWARD_MODELS, identity_model_name
from nphm_core.models.identity_model import load_identity_model, reconstruct
from nphm_core.models.pca_models import HeadPCA
from nphm_core.models.registration_regions import outer_faces
from nphm_core.models.train_expression import load_expression_model
from nphm_core.models.training import TrainingError
from nphm_core.pipeline.atomic import write_json, write_npz
from nphm_core.pipeline.errors import ScanError, one_line
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.pipeline.threads import pin_threads
from nphm_core.registration.config import FlameFitParams
from nphm_core.registration.flame_fit import ScanTarget, fit_subject
from nphm_core.scans.canonical import load_canonical_scan, read_canonical_transform
from nphm_core.scans.morphable import Region, template_model
from nphm_core.scans.render import RenderParams, frame_hits, frontal_camera
from nphm_core.scans.scan_io import Scan, load_scan, save_scan
from nphm_core.scans.viewer import ViewerError

logger = logging.getLogger(__name__)

NEURAL = ("nphm", "npm", "imface")
LINEAR = ("global_pca", "local_pca")


@dataclasses.dataclass(frozen=True)
class DepthInput:
    """What a method sees of one scan: (N, 3) points, (N, 3) normals facing the camera and
    (68, 3) landmarks (NaN where not found), canonical frame, NPHM units."""

    points: np.ndarray
    normals: np.ndarray
    landmarks: np.ndarray


def depth_input(
    layout: Layout, scan_id: ScanId, scan: Scan, params: EvaluateParams, rng: np.random.Generator
) -> DepthInput:
    """Cast a frontal depth map of the aligned scan and sample ``params.points`` of its pixels.

    Raises:
        ScanError: fewer than ``params.min_points`` valid depth pixels.
    """
    camera = frontal_camera(
        scan.vertices, RenderParams(width=params.depth_size, height=params.depth_size, fov_deg=params.fov_deg)
    )
    hits, rays = frame_hits(scan.vertices, scan.faces, camera)
    directions = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    facing = -np.einsum("ij,ij->i", np.nan_to_num(hits.normal), directions)
    # Back faces (scan holes seen from inside) count as seen too: orient normals to the camera.
    valid = hits.hit & (np.abs(facing) > np.cos(np.deg2rad(params.max_incidence_deg)))
    count = int(valid.sum())
    if count < params.min_points:
        raise ScanError(
            f"{layout.scan_mesh(scan_id)}: only {count} valid depth points (evaluate.min_points is {params.min_points})"
        )
    chosen = rng.choice(np.flatnonzero(valid), size=min(params.points, count), replace=False)
    points = camera.centre + hits.t[chosen, None].astype(np.float64) * rays[chosen]
    normals = hits.normal[chosen].astype(np.float64) * np.sign(facing[chosen])[:, None]
    points = points + rng.normal(scale=params.noise_mm / MM_PER_CANONICAL_UNIT, size=points.shape)
    lifted, _ = read_lifted(layout, scan_id)
    return DepthInput(points, normals, read_canonical_transform(layout, scan_id).apply(lifted))


@functools.lru_cache(maxsize=4)
def _neural_models(root: Path, model: str):
    layout = Layout(root)
    return load_identity_model(layout, identity_model_name(model)), load_expression_model(layout, model)


@functools.lru_cache(maxsize=4)
def _pca_model(path: Path) -> HeadPCA:
    return HeadPCA.load(path)


@dataclasses.dataclass
class Reconstruction:
    """A method's mesh of one scan, canonical frame, NPHM units; ``sampled_faces`` (F,)
    bool marks the triangles the metrics sample (None: all); ``codes`` the fitted codes or
    coefficients that give the mesh (name -> values), saved beside it."""

    vertices: np.ndarray
    faces: np.ndarray
    sampled_faces: np.ndarray | None
    seconds: float
    codes: dict[str, list[float]] = dataclasses.field(default_factory=dict)


def registration_topology(layout: Layout) -> dict:
    """The registration topology (faces, face mask, landmark embedding) with ``outer``, the
    (F,) bool outer-surface triangles, and ``data_vertices``, the vertices a mesh fit
    matches observed points to."""
    topology = dict(np.load(layout.registration_topology()))
    topology["outer"] = outer_faces(layout, topology["faces"])
    topology["data_vertices"] = np.unique(topology["faces"][topology["outer"]])
    return topology


def linear_reconstruction(
    model: HeadPCA, observed: DepthInput, topology: dict, fit: EvaluateFitParams, regularisation: float
) -> Reconstruction:
    """Global or Local PCA fitted to one depth input, identity and expression jointly,
    with ridge weight ``regularisation`` (mm^2 per squared coefficient) on both."""
    started = time.perf_counter()
    result = fit_linear_model(
        model,
        PointObservation(observed.points, observed.normals, observed.landmarks),
        topology["data_vertices"],
        topology["landmark_corners"],
        topology["landmark_bary"],
        fit,
        regularisation,
    )
    codes = {"identity": result.identity.tolist(), "expression": result.expression.tolist(), "regularisation": [regularisation]}
    return Reconstruction(result.vertices, topology["faces"], topology["outer"], time.perf_counter() - started, codes)


@dataclasses.dataclass(frozen=True)
class ScanTruth:
    """What a reconstruction is measured against: samples of the scan's surface and the
    subject's registration of the scan (which cuts both into head and face regions)."""

    samples: SurfaceSamples
    registration: np.ndarray


def scan_truth(layout: Layout, scan_id: ScanId, scan: Scan, count: int, rng: np.random.Generator) -> ScanTruth:
    return ScanTruth(sample_surface(scan.vertices, scan.faces, count, rng), load_scan(layout.registration(scan_id)).vertices)


def compare(
    reconstruction: Reconstruction,
    truth: ScanTruth,
    face_mask: np.ndarray,
    count: int,
    seed: int,
    scan_id: ScanId,
    method: str,
) -> dict[str, dict[str, float]]:
    """{"head": metrics, "face": metrics} of ``method``'s reconstruction of ``scan_id``
    against the scan. Its surface samples come from a stream of its own, seeded by
    (``seed``, scan, method), so a method's figures do not depend on which methods were
    scored before it."""
    rng = np.random.default_rng([seed, zlib.crc32(f"{scan_id}/{method}".encode())])
    return surface_comparison(
        reconstruction.vertices,
        reconstruction.faces,
        truth.samples,
        truth.registration,
        face_mask,
        count,
        rng,
        reconstruction.sampled_faces,
    )


@dataclasses.dataclass(frozen=True)
class EvaluateStep:
    """Picklable per-subject work of the ``evaluate`` stage; ``expressions`` maps each
    held-out subject to its registered expressions (the canonical one first), ``canonical``
    to the name of its canonical expression,
    ``linear_regularisation`` each PCA model to its ridge weight (chosen by ``tune_pca``)."""

    layout: Layout
    params: EvaluateParams
    flame_params: FlameFitParams
    canonical: dict[str, str]
    seed: int
    expressions: dict[str, tuple[str, ...]]
    linear_regularisation: dict[str, float]
    threads: int = 1

    def _neural(
        self, model: str, scans: dict[ScanId, DepthInput], identity_fits: dict[str, tuple[torch.Tensor, Reconstruction]]
    ) -> dict[ScanId, Reconstruction]:
        """Identity from the canonical scan, then an expression code per scan. A model whose
        identity network another model of this subject already fitted takes that fit
        (``identity_fits``, by identity model: the same network, points and seed give the
        same code)."""
        identity, expression = _neural_models(self.layout.root, model)
        fit_params = self.params.fit
        canonical = next(scan_id for scan_id in scans if scan_id.expression == self.canonical[scan_id.subject])
        shared = identity_model_name(model)
        if shared not in identity_fits:
            started = time.perf_counter()
            points = torch.as_tensor(scans[canonical].points, dtype=torch.float32)
            code = fit_identity(identity.network, points, identity.codes.mean(dim=0), fit_params, self.seed).code
            mesh = reconstruct(identity.network, code, identity.bounds, self.params.mesh_resolution)
            if len(mesh.faces) == 0:
                raise ScanError("the fitted identity has no surface in the bounding box")
            seconds = time.perf_counter() - started
            identity_fits[shared] = code, Reconstruction(mesh.vertices, mesh.faces, None, seconds, {"identity": code.tolist()})
        code, mesh = identity_fits[shared]
        identity_code = mesh.codes["identity"]
        results = {canonical: mesh}
        features = identity.network.identity_features(code[None]).detach()
        canonical_vertices = torch.as_tensor(mesh.vertices[None], dtype=torch.float32)
        backward = model in BACKWARD_MODELS
        fit = fit_backward_expression if backward else fit_expression
        for scan_id, observed in scans.items():
            if scan_id == canonical:
                continue
            started = time.perf_counter()
            points = torch.as_tensor(observed.points, dtype=torch.float32)
            expression_code = fit(
                identity.network, code, expression.network, points, expression.codes.mean(dim=0), fit_params, self.seed
            ).code
            if backward:
                # A backward model has no map from the canonical mesh: march its posed SDF.
                posed_mesh = reconstruct_posed(
                    identity.network, code, expression.network, expression_code, identity.bounds, self.params.mesh_resolution
                )
                if len(posed_mesh.faces) == 0:
                    raise ScanError(f"{scan_id}: the fitted expression has no surface in the bounding box")
                posed, faces = posed_mesh.vertices, posed_mesh.faces
            else:
                with torch.no_grad():
                    posed = expression.network.deform(canonical_vertices, expression_code[None], features)[0]
                posed, faces = posed.double().numpy(), mesh.faces
            codes = {"identity": identity_code, "expression": expression_code.tolist()}
            results[scan_id] = Reconstruction(posed, faces, None, time.perf_counter() - started, codes)
        return results

    def _linear(self, name: str, observed: DepthInput, topology: dict) -> Reconstruction:
        if name not in self.linear_regularisation:
            raise TrainingError(f"{self.layout.pca_regularisation()}: no ridge weight chosen for {name}; run tune_pca")
        model = _pca_model(self.layout.pca_model(name))
        return linear_reconstruction(model, observed, topology, self.params.fit, self.linear_regularisation[name])

    def _flame(self, observed: DepthInput) -> Reconstruction:
        model = template_model(self.layout)
        started = time.perf_counter()
        face = np.flatnonzero(model.vertex_regions == Region.FACE)
        fit = fit_subject(
            model, [ScanTarget(observed.points, observed.normals, observed.landmarks)], face, self.flame_params
        )
        outer = ~np.isin(model.vertex_regions, [Region.MOUTH])[model.faces].any(axis=1)
        codes = {
            "shape": np.asarray(fit.shape).tolist(), "expression": np.asarray(fit.expression[0]).tolist(),
            "jaw_axis_angle": np.asarray(fit.jaw[0]).tolist(), "scale": [float(fit.scale)],
        }  # fmt: skip
        return Reconstruction(fit.vertices[0], model.faces, outer, time.perf_counter() - started, codes)

    def __call__(self, subject: SubjectId) -> dict:
        pin_threads(self.threads)
        layout, params = self.layout, self.params
        scan_ids = [ScanId(subject.subject, expression) for expression in self.expressions[subject.subject]]
        rng = np.random.default_rng([self.seed, int.from_bytes(subject.subject.encode(), "little") % 2**32])
        topology = registration_topology(layout)
        results: dict[str, dict] = {str(scan_id): {} for scan_id in scan_ids}
        inputs, truths, scan_layers = {}, {}, {}
        for scan_id in scan_ids:
            scan = load_canonical_scan(layout, scan_id)
            try:
                inputs[scan_id] = depth_input(layout, scan_id, scan, params, rng)
            except ScanError as error:
                results[str(scan_id)] = {method: {"error": str(error)} for method in params.methods}
                continue
            write_npz(
                layout.evaluation_input(scan_id),
                points=inputs[scan_id].points,
                normals=inputs[scan_id].normals,
                landmarks=inputs[scan_id].landmarks,
            )
            truths[scan_id] = scan_truth(layout, scan_id, scan, params.metric_points, rng)
            scan_layers[scan_id] = scan_layer(scan)

        meshes: dict[ScanId, dict[str, tuple[np.ndarray, np.ndarray]]] = {scan_id: {} for scan_id in inputs}
        identity_fits: dict[str, tuple[torch.Tensor, Reconstruction]] = {}

        def score(scan_id: ScanId, method: str, reconstruction: Reconstruction) -> None:
            meshes[scan_id][method] = (reconstruction.vertices, reconstruction.faces)
            save_scan(
                layout.evaluation_mesh(scan_id, method),
                Scan(vertices=reconstruction.vertices, faces=reconstruction.faces),
            )
            write_json(layout.evaluation_codes(scan_id, method), {"method": method, **reconstruction.codes})
            metrics = compare(
                reconstruction, truths[scan_id], topology["face_mask"], params.metric_points, self.seed, scan_id, method
            )
            results[str(scan_id)][method] = {**metrics, "seconds_per_fit": reconstruction.seconds}

        for method in params.methods:
            try:
                if method in NEURAL:
                    canonical = self.canonical[subject.subject]
                    if not any(s.expression == canonical for s in inputs):
                        raise ScanError(f"no usable {canonical} scan to fit the identity to")
                    fitted = self._neural(method, inputs, identity_fits)
                else:
                    fitted = {}
                    for scan_id, observed in inputs.items():
                        try:
                            fitted[scan_id] = (
                                self._linear(method, observed, topology)
                                if method in LINEAR
                                else self._flame(observed)
                            )
                        except (ScanError, ValueError) as error:
                            results[str(scan_id)][method] = {"error": one_line(error)}
                for scan_id, reconstruction in fitted.items():
                    score(scan_id, method, reconstruction)
            except (ScanError, TrainingError, ValueError, OSError) as error:
                for scan_id in inputs:
                    results[str(scan_id)].setdefault(method, {"error": f"{method}: {one_line(error)}"})
        for scan_id, observed in inputs.items():
            try:
                write_scan_page(layout, scan_id, observed.points, scan_layers[scan_id], meshes[scan_id], results[str(scan_id)])
            except ViewerError as error:  # the figures stand without their page
                logger.warning("%s: no 3D page: %s", scan_id, error)
        for scan_id, by_method in results.items():
            for method, value in by_method.items():
                if "error" in value:
                    logger.warning("%s %s: %s", scan_id, method, value["error"])
        return {"scans": results, "canonical_expression": self.canonical[subject.subject]}


def model_artifacts_fingerprint(layout: Layout, methods: list[str]) -> str:
    """Hash of the trained artifacts the methods read, so retrained models refit."""
    paths = {
        **{
            model: [layout.checkpoint("identity", identity_model_name(model)), layout.checkpoint("expression", model)]
            for model in NEURAL
        },
        "global_pca": [layout.pca_model("global_pca"), layout.pca_regularisation()],
        "local_pca": [layout.pca_model("local_pca"), layout.pca_regularisation()],
        "flame": [layout.template_model()],
    }
    digest = hashlib.sha256()
    for method in methods:
        for path in paths[method]:
            digest.update(path.read_bytes() if path.exists() else b"missing")
    return digest.hexdigest()[:16]
