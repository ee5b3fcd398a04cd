"""Self-contained HTML pages that show meshes and points in 3D, offline.

A page holds panels side by side, each a list of named layers (a mesh, or points), all
seen by one camera: orbit, zoom and pan move every panel together, a checkbox per layer
name shows or hides it in every panel, a button resets the view, another saves a PNG of
the canvas. The viewer is three.js (the npm package, pinned in ``viewer/package.json``)
bundled with ``viewer/src/viewer.js`` by ``make setup`` into ``viewer/dist/viewer.js`` and
inlined into every page, so a page opens from disk with no network. Third-party code is
installed by the set-up, never committed.

To keep a page small, a mesh above ``max_faces`` triangles is decimated with
``fast-simplification`` (its colours taken from the nearest original vertex), positions
are stored as 16-bit integers over the page's bounding box (at most 1/65535 of the box,
0.006 mm for a 400 mm head) and colours as 8-bit RGB, each array gzip-compressed and
base64 in one JSON block (``mtime=0``: the same scene writes the same bytes).
"""

from __future__ import annotations

import base64
import dataclasses
import gzip
import json
import logging
from pathlib import Path

import fast_simplification
import numpy as np
from scipy.spatial import cKDTree

from nphm_core.pipeline.atomic import write_bytes

logger = logging.getLogger(__name__)

BUNDLE = Path(__file__).resolve().parents[2] / "viewer" / "dist" / "viewer.js"
"""The viewer's JavaScript, built by ``make setup`` (``npm ci`` and ``npm run build`` in ``viewer/``)."""

CODE_ASSETS = ("viewer/package-lock.json", "viewer/src/viewer.js")
"""What the bundle is built from: a stage that writes pages depends on them as on its code
(``nphm_core.pipeline.stage_code.stage_code_files``)."""

MAX_FACES = 300_000
"""Triangles a mesh layer keeps at most; more are decimated before writing."""


class ViewerError(Exception):
    """A page cannot be written (the viewer bundle is missing); the message is one line."""


@dataclasses.dataclass
class Layer:
    """One named thing drawn in a panel.

    Attributes:
        name: shown beside its checkbox; layers of one name in several panels toggle together.
        vertices: (N, 3) float positions, any frame and unit shared by the page.
        faces: (F, 3) int triangles, or None for points.
        colors: (N, 3) uint8 RGB per vertex, or None for ``color``.
        color: one colour for the whole layer, ``#rrggbb``.
        visible: shown when the page opens.
        point_size: points' size in pixels.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray | None = None
    colors: np.ndarray | None = None
    color: str = "#b8b8b8"
    visible: bool = True
    point_size: float = 4.0


@dataclasses.dataclass
class Panel:
    title: str
    layers: list[Layer]


@dataclasses.dataclass
class ColourBar:
    """A horizontal colour ramp under the view: ``colors`` (K, 3) uint8 from ``low`` to ``high``."""

    label: str
    low: float
    high: float
    unit: str
    colors: np.ndarray


def _b64(array: np.ndarray) -> str:
    """gzip, then base64: the page's encoding of one array (the viewer inflates it natively)."""
    return base64.b64encode(gzip.compress(np.ascontiguousarray(array).tobytes(), compresslevel=6, mtime=0)).decode("ascii")


def decimated(layer: Layer, max_faces: int = MAX_FACES) -> Layer:
    """``layer`` with at most ``max_faces`` triangles (unchanged when it has fewer or is points)."""
    if layer.faces is None or len(layer.faces) <= max_faces:
        return layer
    vertices = np.asarray(layer.vertices, dtype=np.float32)
    kept, faces = fast_simplification.simplify(
        vertices, np.asarray(layer.faces, dtype=np.int32), target_reduction=1.0 - max_faces / len(layer.faces)
    )
    colors = None
    if layer.colors is not None:
        colors = np.asarray(layer.colors)[cKDTree(vertices).query(kept, workers=-1)[1]]
    logger.debug("%s: decimated %d -> %d faces for the page", layer.name, len(layer.faces), len(faces))
    return dataclasses.replace(layer, vertices=kept, faces=faces, colors=colors)


def _encoded(layer: Layer, low: np.ndarray, span: np.ndarray) -> dict:
    vertices = np.asarray(layer.vertices, dtype=np.float64)
    quantised = np.rint((vertices - low) / span * 65535).clip(0, 65535).astype(np.uint16)
    out = {
        "name": layer.name,
        "kind": "points" if layer.faces is None else "mesh",
        "positions": _b64(quantised),
        "visible": layer.visible,
        "color": layer.color,
        "point_size": layer.point_size,
        "colors": None if layer.colors is None else _b64(np.asarray(layer.colors, dtype=np.uint8).reshape(-1, 3)),
    }
    if layer.faces is not None:
        out["faces"] = _b64(np.asarray(layer.faces, dtype=np.uint32))
    return out


def page_html(title: str, panels: list[Panel], colour_bar: ColourBar | None = None, max_faces: int = MAX_FACES) -> str:
    """The page: the bundle inlined, the scene as JSON (see the module docstring).

    Raises:
        ViewerError: the bundle has not been built.
        ValueError: no layer, or non-finite vertices.
    """
    if not BUNDLE.is_file():
        raise ViewerError(f"{BUNDLE}: the 3D viewer is not built (run make setup; it needs npm)")
    panels = [Panel(p.title, [decimated(layer, max_faces) for layer in p.layers]) for p in panels]
    every = [np.asarray(layer.vertices, dtype=np.float64) for panel in panels for layer in panel.layers if len(layer.vertices)]
    if not every:
        raise ValueError("a viewer page needs at least one layer with vertices")
    stacked = np.concatenate(every)
    if not np.isfinite(stacked).all():
        raise ValueError("a viewer layer has non-finite vertices")
    low, high = stacked.min(axis=0), stacked.max(axis=0)
    span = np.maximum(high - low, 1e-12)
    scene = {
        "title": title,
        "box": {"min": low.tolist(), "max": (low + span).tolist()},
        "panels": [{"title": p.title, "layers": [_encoded(layer, low, span) for layer in p.layers]} for p in panels],
        "colour_bar": None
        if colour_bar is None
        else {
            "label": colour_bar.label,
            "min": f"{colour_bar.low:g}",
            "max": f"{colour_bar.high:g}",
            "unit": colour_bar.unit,
            "colors": np.asarray(colour_bar.colors, dtype=int).tolist(),
        },
    }
    # "</" cannot end the JSON's script element early once escaped.
    data = json.dumps(scene, separators=(",", ":")).replace("</", "<\\/")
    script = BUNDLE.read_text().replace("</script", "<\\/script")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{_escape(title)}</title>
<style>
html, body {{ margin: 0; height: 100%; font: 13px sans-serif; color: #222; background: #fff; }}
body {{ display: flex; flex-direction: column; }}
#bar {{ display: flex; gap: 14px; align-items: center; padding: 6px 10px; border-bottom: 1px solid #ddd; flex-wrap: wrap; }}
#bar h1 {{ font-size: 14px; margin: 0 8px 0 0; }}
#labels {{ display: flex; }}
#labels .panel-title {{ flex: 1; text-align: center; padding: 4px; font-weight: bold; }}
#view {{ flex: 1; position: relative; min-height: 0; }}
#view canvas {{ position: absolute; width: 100%; height: 100%; display: block; }}
#legend {{ position: absolute; bottom: 10px; left: 10px; width: 260px; z-index: 1; }}
.colour-bar .ramp {{ height: 12px; border: 1px solid #999; }}
.colour-bar .ends {{ display: flex; justify-content: space-between; }}
</style></head>
<body>
<div id="bar"><h1>{_escape(title)}</h1><span id="layers"></span>
<button id="reset">reset view</button><button id="screenshot">screenshot</button></div>
<div id="labels"></div>
<div id="view"><div id="legend"></div></div>
<script id="nphm-scene" type="application/json">{data}</script>
<script>{script}</script>
</body></html>
"""


def write_viewer(
    path: Path, title: str, panels: list[Panel], colour_bar: ColourBar | None = None, max_faces: int = MAX_FACES
) -> Path:
    """Write :func:`page_html` to ``path`` atomically; returns ``path``."""
    write_bytes(path, page_html(title, panels, colour_bar, max_faces).encode())
    return Path(path)


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
