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
"""

from __future__ import annotations

import logging
import pickle
import shutil
from pathlib import Path

import numpy as np

from nphm_core.core.atomic import atomic_path, write_json, write_npy
from nphm_core.core.canonical import load_canonical_scan, read_canonical_transform
from nphm_core.core.layout import Layout, ScanId
from nphm_core.core.morphable import IBUG68_INNER, MorphableModel
from nphm_core.core.runner import read_report
from nphm_core.core.scan_io import save_scan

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
