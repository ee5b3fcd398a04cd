"""Identity and expression supervision of one training subject (stage ``sample_sdf``).

Identity: points with normals on the subject's canonical scan (canonical frame), split
into face and non-face by their distance to the registration's face region.
Expression: (neutral point, posed point) pairs on the face region, one block per
registered expression: a barycentric point of the shared registration topology, offset
along the normal by N(0, sigma) (sigma from ``normal_offsets``, half the pairs each),
taken on the neutral and on the posed registration with the same barycentrics and the
same offset. Half of each block is sampled by area on the neutral registration, half on
the posed one ("both directions"), so neither side's stretched regions are starved.

Posed space (for the backward-deformation baseline): points with normals on every
registered expression's scan, split into face and non-face the same way against that
expression's registration, one block per expression.

Every array is a plain ``.npy`` file with shuffled rows: a training step reads a random
subset through a memory map (:class:`SubjectSamples`) without loading the rest, and the
supervision of thousands of subjects stays a few files each.
"""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
from scipy.spatial import cKDTree

from nphm_core.geometry.normals import vertex_normals
from nphm_core.geometry.sampling import sample_barycentric
from nphm_core.geometry.surface_metrics import sample_surface
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT
from nphm_core.models.config import SampleSdfParams
from nphm_core.pipeline.atomic import write_json, write_npy
from nphm_core.pipeline.errors import ScanError, one_line
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.pipeline.runner import SKIPPED, ItemRecord, StageReport, read_report
from nphm_core.scans.canonical import load_canonical_scan
from nphm_core.scans.morphable import barycentric_points
from nphm_core.scans.scan_io import load_scan

logger = logging.getLogger(__name__)

SURFACE_PARTS = ("face", "non_face")


def expression_pairs(
    neutral: np.ndarray,
    posed: np.ndarray,
    faces: np.ndarray,
    count: int,
    offsets: list[float],
    rng: np.random.Generator,
) -> np.ndarray:
    """(count, 6) float32 [neutral point, posed point] on ``faces`` of two registrations.

    Args:
        neutral, posed: (V, 3) registrations of one subject in a shared topology,
            canonical frame, NPHM units.
        faces: (F, 3) the triangles to sample (the face region).
        count: pairs; the first half is sampled by area on ``neutral``, the rest on ``posed``.
        offsets: stds of the offset along the normal (NPHM units), one per equal share.
    """
    halves = (count // 2, count - count // 2)
    face_ids, bary = zip(*(sample_barycentric(mesh, faces, n, rng) for mesh, n in zip((neutral, posed), halves)))
    face_ids, bary = np.concatenate(face_ids), np.concatenate(bary)
    sigma = np.asarray(offsets)[np.arange(count) * len(offsets) // count]
    offset = rng.normal(size=count) * sigma
    ends = []
    for mesh in (neutral, posed):
        normals = barycentric_points(vertex_normals(mesh, faces), faces, face_ids, bary)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        ends.append(barycentric_points(mesh, faces, face_ids, bary) + offset[:, None] * normals)
    return np.concatenate(ends, axis=1)[rng.permutation(count)].astype(np.float32)


def canonical_expressions(
    layout: Layout, value: str | int, items: dict[SubjectId, str], registered: dict[str, list[str]]
) -> tuple[dict[str, str], list[ItemRecord]]:
    """The canonical expression's name for each subject of ``items``, and skip records
    for the subjects that have none.

    Args:
        layout: where the acquire report lists each subject's expression folders.
        value: ``sample_sdf.canonical_expression``: a name, or a position among the
            subject's acquired expressions in sorted order (failed scans keep their place,
            so ``0`` is the folder ``000`` of an NPHM-release subject even when it failed).
        items: the subjects about to run.
        registered: subject -> its registered expressions.
    """
    acquired: dict[str, list[str]] = {}
    for record in read_report(layout, "acquire").records:
        subject, _, expression = record.item.partition("/")
        if expression and expression != "-":
            acquired.setdefault(subject, []).append(expression)
    names, skipped = {}, []
    for subject in items:
        expressions = sorted(acquired.get(subject.subject, registered.get(subject.subject, [])))
        if isinstance(value, int):
            name = expressions[value] if value < len(expressions) else None
            wanted = f"position {value} (its expressions: {', '.join(expressions) or 'none'})"
        else:
            name = value if value in expressions else None
            wanted = f"{value!r} (its expressions: {', '.join(expressions) or 'none'})"
        if name is None:
            reason = f"subject {subject}: no canonical expression {wanted}; see sample_sdf.canonical_expression"
        elif name not in registered.get(subject.subject, []):
            reason = f"subject {subject}: its canonical scan {subject}/{name} was not registered (see data/arap_refine/report.json)"
        else:
            names[subject.subject] = name
            continue
        skipped.append(ItemRecord(subject.subject, SKIPPED, reason=reason))
    return names, skipped


def surface_parts(
    layout: Layout,
    scan_id: ScanId,
    face_vertices: np.ndarray,
    counts: dict[str, int],
    face_distance_mm: float,
    rng: np.random.Generator,
) -> tuple[dict[str, np.ndarray], float]:
    """Surface samples of one aligned scan, split by distance to its registration's face.

    Args:
        layout: where the scan is.
        scan_id: the scan (its canonical-frame mesh is read).
        face_vertices: (M, 3) the face-region vertices of the scan's registration,
            canonical frame, NPHM units.
        counts: points per part (``face``, ``non_face``).
        face_distance_mm: a triangle whose centroid is nearer the face vertices is face.
        rng: the random draws.

    Returns:
        (part -> (count, 6) float32 [point, normal], the share of triangles on the face).

    Raises:
        ScanError: a part has no surface.
    """
    scan = load_canonical_scan(layout, scan_id)
    centroids = scan.vertices[scan.faces].mean(axis=1)
    distance = cKDTree(face_vertices).query(centroids, workers=-1)[0] * MM_PER_CANONICAL_UNIT
    on_face = distance < face_distance_mm
    parts = {}
    for part, mask in (("face", on_face), ("non_face", ~on_face)):
        try:
            samples = sample_surface(scan.vertices, scan.faces, counts[part], rng, face_mask=mask)
        except ValueError as error:
            raise ScanError(f"{layout.scan_mesh(scan_id)}: no {part} surface to sample ({error})") from None
        parts[part] = np.concatenate([samples.points, samples.normals], axis=1).astype(np.float32)
    return parts, float(on_face.mean())


@dataclasses.dataclass(frozen=True)
class SampleSdfStep:
    """Picklable per-subject work of the ``sample_sdf`` stage.

    ``expressions`` maps each subject to its registered expressions, ``canonical`` to the
    name of its canonical one (:func:`canonical_expressions`).
    """

    layout: Layout
    params: SampleSdfParams
    seed: int
    expressions: dict[str, tuple[str, ...]]
    canonical: dict[str, str]

    def __call__(self, subject: SubjectId) -> dict:
        params, layout = self.params, self.layout
        rng = np.random.default_rng([self.seed, int.from_bytes(subject.subject.encode(), "little") % 2**32])
        canonical_name = self.canonical[subject.subject]
        canonical = ScanId(subject.subject, canonical_name)
        expressions = self.expressions[subject.subject]
        topology = np.load(layout.registration_topology())
        faces, face_mask = topology["faces"], topology["face_mask"]
        face_faces = face_mask[faces].all(axis=1)
        registrations = {
            name: load_scan(layout.registration(ScanId(subject.subject, name))).vertices for name in expressions
        }
        neutral = registrations[canonical_name]

        counts = {"face": params.face_points, "non_face": params.non_face_points}
        parts, face_share = surface_parts(layout, canonical, neutral[face_mask], counts, params.face_distance_mm, rng)
        for part, samples in parts.items():
            write_npy(layout.surface_samples(subject, part), samples)

        pairs = np.stack(
            [
                expression_pairs(
                    neutral, registrations[name], faces[face_faces], params.pairs_per_scan, params.normal_offsets, rng
                )
                for name in expressions
            ]
        )
        write_npy(layout.expression_pairs(subject), pairs)
        # Drawn after the canonical samples and the pairs, so that adding them left those as they were.
        posed_counts = {"face": params.posed_face_points, "non_face": params.posed_non_face_points}
        posed = []
        for name in expressions:
            posed_parts, _ = surface_parts(
                layout, ScanId(subject.subject, name), registrations[name][face_mask], posed_counts,
                params.face_distance_mm, rng,
            )  # fmt: skip
            block = np.concatenate(list(posed_parts.values()))
            posed.append(block[rng.permutation(len(block))])
        write_npy(layout.posed_surface_samples(subject), np.stack(posed))
        held_back = int(round(params.held_back_share * params.pairs_per_scan))
        write_json(
            layout.sample_manifest(subject),
            {
                "canonical_expression": canonical_name,
                "expressions": list(expressions),
                "surface_points": counts,
                "posed_surface_points": posed_counts,
                "pairs_per_scan": params.pairs_per_scan,
                "training_pairs": params.pairs_per_scan - held_back,
                "held_back_pairs": held_back,
            },
        )
        displacement = np.linalg.norm(pairs[:, :, 3:] - pairs[:, :, :3], axis=2).mean(axis=1) * MM_PER_CANONICAL_UNIT
        return {
            "face_share": face_share,
            "expressions": len(expressions),
            "mean_displacement_mm": {name: float(d) for name, d in zip(expressions, displacement)},
        }


@dataclasses.dataclass
class SubjectSamples:
    """Memory-mapped supervision of one subject; reads random rows without loading the rest.

    Raises :class:`ValueError` naming the file when a chunk is missing, truncated, of the
    wrong shape or holds non-finite values in the rows read.
    """

    layout: Layout
    subject: SubjectId

    def __post_init__(self) -> None:
        manifest_path = self.layout.sample_manifest(self.subject)
        try:
            self.manifest = json.loads(manifest_path.read_text())
        except (OSError, ValueError) as error:
            raise ValueError(f"{manifest_path}: missing or unreadable sample manifest ({error})") from None
        self.surface = {part: self._open(self.layout.surface_samples(self.subject, part), 2) for part in SURFACE_PARTS}
        self.pairs = self._open(self.layout.expression_pairs(self.subject), 3)
        self.posed = self._open(self.layout.posed_surface_samples(self.subject), 3)
        for path, array in (
            (self.layout.expression_pairs(self.subject), self.pairs),
            (self.layout.posed_surface_samples(self.subject), self.posed),
        ):
            if array.shape[0] != len(self.manifest["expressions"]):
                raise ValueError(
                    f"{path}: {array.shape[0]} expression blocks, manifest lists {len(self.manifest['expressions'])}"
                )

    @staticmethod
    def _open(path, ndim: int) -> np.ndarray:
        try:
            array = np.load(path, mmap_mode="r")
        except FileNotFoundError:
            raise ValueError(f"{path}: missing sample chunk") from None
        except (OSError, ValueError) as error:
            raise ValueError(f"{path}: corrupt sample chunk ({one_line(error)})") from None
        if array.ndim != ndim or array.shape[-1] != 6 or array.dtype != np.float32 or array.shape[-2] == 0:
            raise ValueError(f"{path}: expected a float32 array (..., N, 6), got {array.dtype} {array.shape}")
        return array

    @staticmethod
    def _rows(array: np.ndarray, path, rows: np.ndarray) -> np.ndarray:
        values = np.asarray(array[rows])
        if not np.isfinite(values).all():
            raise ValueError(f"{path}: non-finite values in the sample rows read")
        return values

    def surface_points(self, part: str, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, 6) random [point, normal] rows of ``part`` (face / non_face)."""
        array = self.surface[part]
        rows = np.sort(rng.choice(len(array), size=count, replace=count > len(array)))
        return self._rows(array, self.layout.surface_samples(self.subject, part), rows)

    def posed_surface_points(self, expression: int, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, 6) random [point, normal] rows on the scan of one expression (posed space)."""
        array = self.posed[expression]
        rows = np.sort(rng.choice(len(array), size=count, replace=count > len(array)))
        return self._rows(array, self.layout.posed_surface_samples(self.subject), rows)

    def training_pairs(self, expression: int, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, 6) random [neutral, posed] rows of one expression, held-back rows excluded."""
        available = self.manifest["training_pairs"]
        rows = np.sort(rng.choice(available, size=count, replace=count > available))
        return self._rows(self.pairs[expression], self.layout.expression_pairs(self.subject), rows)

    def held_back_pairs(self, expression: int) -> np.ndarray:
        """(H, 6) the pairs of one expression that training never reads."""
        start = self.manifest["training_pairs"]
        return self._rows(
            self.pairs[expression], self.layout.expression_pairs(self.subject), np.arange(start, self.pairs.shape[1])
        )


def sample_sdf_metrics(report: StageReport) -> dict:
    ok = [record for record in report.records if record.ok]
    return {
        "subjects": len(report.records),
        "sampled": len(ok),
        "face_share": sum(record.values["face_share"] for record in ok) / len(ok) if ok else None,
        "seconds_per_subject": report.seconds_per_item(),
    }
