"""Registrations back in the field's layouts: an NPHM-release tree and FLAME files that
standard FLAME loaders read.

The NPHM release (as its reference code reads it) holds, per scan,
``<subject>/<expression>/{scan.ply, flame.ply, registration.ply, s.npy, R.npy, t.npy}``
with every mesh in NPHM space and ``x_nphm = s * x_raw @ R.T + t`` (row vectors), which is
rigid_align's similarity. :func:`export_release` writes that tree from the pipeline's
artifacts. :func:`export_flame` writes the template model as ``FLAME_NEUTRAL.pkl`` with
``shapedirs`` laid out as FLAME 2020/2023's (300 identity columns, then 100 expression
columns; the model's own components first in each block, zeros after) and the static
landmark embedding as ``flame_static_embedding.pkl`` (``lmk_face_idx``, ``lmk_b_coords``
of the 51 inner iBUG landmarks), the files ``smplx``'s FLAME reads from its model folder.

The reference's ``DataManager`` reads landmarks and facial anchors of a registration at
vertex ids fixed for its own template (``lm_inds_upsampled``, ``anchor_indices``), which
on this pipeline's registration topology land far from either. :func:`export_indices`
writes this topology's ids (and the landmarks' barycentric embedding) beside the tree, and
a ``neutrals.json`` naming each subject's canonical expression folder, for a client to
use in their place.
"""

from __future__ import annotations

import logging
import pickle
import shutil
from pathlib import Path

import numpy as np

from nphm_core.pipeline.atomic import atomic_path, write_json, write_npy, write_npz
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.runner import read_report
from nphm_core.scans.canonical import load_canonical_scan, read_canonical_transform
from nphm_core.scans.morphable import IBUG68_INNER, MorphableModel
from nphm_core.scans.scan_io import save_scan

logger = logging.getLogger(__name__)

FLAME_SHAPE_COLUMNS = 300
FLAME_EXPRESSION_COLUMNS = 100
"""FLAME 2020/2023's ``shapedirs`` blocks: loaders take expression columns from 300 on."""


def copy_file(source: Path, target: Path) -> None:
    """Copy ``source`` onto ``target`` atomically (a killed export leaves no half file)."""
    with atomic_path(target) as tmp:
        shutil.copyfile(source, tmp)


def _numbers(names: list[str]) -> dict[str, str]:
    """name -> three-digit folder: its own number when every name is one, else its rank."""
    if all(name.isdigit() for name in names) and len({int(name) for name in names}) == len(names):
        return {name: f"{int(name):03d}" for name in names}
    return {name: f"{rank:03d}" for rank, name in enumerate(names)}


def export_release(layout: Layout, out: Path, numbered: bool = False) -> dict[str, str]:
    """Write every registered scan as the NPHM release lays it out.

    Args:
        layout: the pipeline's artifacts (``arap_refine`` done).
        out: the tree's root.
        numbered: name folders by number (as the reference code's data manager expects):
            names that are all numbers already (an NPHM-release folder) keep theirs,
            zero-padded to three digits; otherwise ``000``, ``001``, ... in sorted order.
            Subjects, and each subject's expressions, are numbered apart; the map from
            folder to id goes to ``ids.json``.

    Returns:
        ``"<subject>/<expression>"`` folder of each exported scan -> its scan id.
    """
    scans = sorted(ScanId.parse(record.item) for record in read_report(layout, "arap_refine").records if record.ok)
    subjects = _numbers(sorted({scan.subject for scan in scans}))
    exported: dict[str, str] = {}
    for scan in scans:
        subject, expression = scan.subject, scan.expression
        if numbered:
            own = _numbers(sorted(s.expression for s in scans if s.subject == scan.subject))
            subject, expression = subjects[subject], own[expression]
        folder = out / subject / expression
        save_scan(folder / "scan.ply", load_canonical_scan(layout, scan))
        copy_file(layout.flame_mesh(scan), folder / "flame.ply")
        copy_file(layout.registration(scan), folder / "registration.ply")
        transform = read_canonical_transform(layout, scan)
        write_npy(folder / "s.npy", np.asarray(transform.scale, dtype=np.float64))
        write_npy(folder / "R.npy", np.asarray(transform.rotation, dtype=np.float64))
        write_npy(folder / "t.npy", np.asarray(transform.translation, dtype=np.float64))
        exported[f"{subject}/{expression}"] = str(scan)
    write_json(
        out / "ids.json",
        {
            "maps": "folder -> this pipeline's scan id",
            "frame": "meshes in NPHM space; x_nphm = s * x_raw @ R.T + t (row vectors)",
            "scans": exported,
        },
    )
    logger.info("exported %d registered scans to %s", len(exported), out)
    return exported


REFERENCE_README = """# Registrations exported by the NPHM pipeline

Per scan, `<subject>/<expression>/`: `scan.ply`, `flame.ply`, `registration.ply` (NPHM
space) and `s.npy`, `R.npy`, `t.npy` (`x_nphm = s * x_raw @ R.T + t`, row vectors).
`ids.json` maps each folder to the pipeline's scan id.

## Indices of this registration topology

The registrations here are NOT in the reference template's topology. The reference
code's `DataManager.get_landmarks` and `DataManager.get_facial_anchors` index a
registration with vertex ids fixed for its own template (`lm_inds_upsampled`,
`anchor_indices`); on these meshes they fall on unrelated vertices, with no error.
Use these files instead:

- `landmark_indices.npy`: (68,) int64, the registration vertex nearest each iBUG-68
  landmark (iBUG order): `registration.vertices[landmark_indices]`. Point the
  reference's `lm_inds_upsampled` (or pass `lm_inds=`) at it.
- `landmark_embedding.npz`: `corners` (68, 3) int64 vertex ids and `bary` (68, 3)
  float64 weights; `(vertices[corners] * bary[..., None]).sum(1)` gives the landmarks
  exactly, rather than at the nearest vertex.
- `anchor_indices.npy`: (K,) int64, the trained identity model's anchors
  (registration vertex ids, in the model's anchor order), where the model was trained
  before the export; use it for `anchor_indices`.
- `neutrals.json`: subject folder -> the folder of its canonical (neutral) expression,
  as `sample_sdf.canonical_expression` chose it; the reference's `neutrals_open.json`
  plays this part.
- `flame/`: the template model as FLAME files (`FLAME_NEUTRAL.pkl`,
  `flame_static_embedding.pkl`, the 51 inner landmarks) for FLAME loaders.
"""


def export_indices(
    layout: Layout, out: Path, exported: dict[str, str], neutrals: dict[str, str], anchor_ids: np.ndarray | None
) -> None:
    """Write what a client needs to read the exported registrations at the right vertices.

    Args:
        layout: the pipeline's artifacts (``arap_refine`` done).
        out: the tree :func:`export_release` wrote.
        exported: its folder -> scan id map.
        neutrals: subject id -> its canonical expression name (subjects without one are left out).
        anchor_ids: (K,) int64 registration vertex ids of the identity model's anchors, or None.
    """
    topology = np.load(layout.registration_topology())
    corners, bary = topology["landmark_corners"].astype(np.int64), topology["landmark_bary"].astype(np.float64)
    write_npy(out / "landmark_indices.npy", topology["landmark_vertices"].astype(np.int64))
    write_npz(out / "landmark_embedding.npz", corners=corners, bary=bary)
    if anchor_ids is not None:
        write_npy(out / "anchor_indices.npy", np.asarray(anchor_ids, dtype=np.int64))
    folder_of = {scan_id: folder for folder, scan_id in exported.items()}
    chosen = {}
    for subject, expression in sorted(neutrals.items()):
        folder = folder_of.get(f"{subject}/{expression}")
        if folder is not None:
            subject_folder, expression_folder = folder.split("/")
            chosen[subject_folder] = expression_folder
    write_json(out / "neutrals.json", chosen)
    with atomic_path(out / "README.md") as tmp:
        tmp.write_text(REFERENCE_README)


def export_flame(model: MorphableModel, folder: Path) -> None:
    """``FLAME_NEUTRAL.pkl`` and ``flame_static_embedding.pkl`` in ``folder`` (see the module docstring).

    Raises:
        ValueError: the model has more identity or expression components than FLAME's blocks hold.
    """
    if model.num_shape > FLAME_SHAPE_COLUMNS or model.num_expression > FLAME_EXPRESSION_COLUMNS:
        raise ValueError(
            f"{model.num_shape} identity and {model.num_expression} expression components do not fit "
            f"FLAME's {FLAME_SHAPE_COLUMNS} + {FLAME_EXPRESSION_COLUMNS}"
        )
    shapedirs = np.zeros((model.num_vertices, 3, FLAME_SHAPE_COLUMNS + FLAME_EXPRESSION_COLUMNS))
    shapedirs[:, :, : model.num_shape] = model.shapedirs[:, :, : model.num_shape]
    shapedirs[:, :, FLAME_SHAPE_COLUMNS : FLAME_SHAPE_COLUMNS + model.num_expression] = model.shapedirs[:, :, model.num_shape :]
    flame = model.flame_arrays(shapedirs)
    embedding = {
        "lmk_face_idx": model.landmark_faces[IBUG68_INNER].astype(np.int64),
        "lmk_b_coords": model.landmark_bary[IBUG68_INNER].astype(np.float64),
    }
    for name, payload in (("FLAME_NEUTRAL.pkl", flame), ("flame_static_embedding.pkl", embedding)):
        with atomic_path(folder / name) as tmp:
            with open(tmp, "wb") as handle:
                pickle.dump(payload, handle, protocol=4)
