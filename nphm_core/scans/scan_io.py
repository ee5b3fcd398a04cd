"""Reading and writing a user's raw scans (PLY or OBJ triangle meshes, optionally coloured).

A scan stays in its own frame and units here; aligning it to the NPHM frame is a later
stage. Colour comes from vertex colours, from a texture image (OBJ + MTL + image, or PLY
with per-vertex ``texture_u``/``texture_v`` or ``s``/``t`` and a
``comment TextureFile <name>`` header line), or is absent. Scans are written as binary
PLY with vertex colours, textures baked into those colours.

Anything wrong with the file itself raises :class:`~nphm_core.pipeline.errors.ScanError` with one
line naming the file; a missing texture image only logs a warning and leaves the scan
uncoloured. The files a scan names (material library, texture image) are read through
:func:`~nphm_core.scans.scan_assets.read_scan_asset` alone, held to lie in ``asset_root``.
"""
from __future__ import annotations

import dataclasses
import io
import logging
import re
from pathlib import Path

import numpy as np
import PIL.Image
import trimesh

from nphm_core.pipeline.atomic import write_bytes
from nphm_core.pipeline.errors import ScanError, one_line
from nphm_core.scans.scan_assets import MATERIAL_SUFFIX, read_scan_asset

log = logging.getLogger(__name__)

SCAN_SUFFIXES = (".ply", ".obj")
PLY_TEXTURE_FILE_KEYWORD = "texturefile"
"""PLY header comments name the texture as ``comment TextureFile <name>``."""

PLY_HEADER_BYTES = 1 << 16
"""The most of a PLY read as its header (real headers are far shorter)."""


@dataclasses.dataclass
class Scan:
    """A triangle mesh in its scan frame and scan units.

    Attributes:
        vertices: (N, 3) float64 positions.
        faces: (F, 3) int64 vertex ids.
        vertex_colors: (N, 3) uint8 RGB, or None.
        uv: (N, 2) float64 texture coordinates (origin at the image's bottom left), or None.
        texture: (H, W, 3) uint8 RGB image that ``uv`` points into, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None


def load_scan(path: Path | str, asset_root: Path | None = None) -> Scan:
    """Read a PLY or OBJ scan, keeping the file's vertex order.

    Polygons are split into triangles. OBJ vertices that carry several texture
    coordinates (texture seams) are duplicated, one copy per coordinate, and OBJ vertices
    used by no face are dropped (trimesh's OBJ reader); otherwise the vertices are the
    file's, in its order.

    Args:
        path: the scan file.
        asset_root: the folder every file the scan names must lie in (default: the
            scan's folder; the folder source passes its ``data.root``).

    Raises:
        ScanError: the file is missing, unreadable, empty, has no faces or no surface,
            has NaN or infinite coordinates, or faces that index missing vertices; a PLY
            whose header does not start with ``ply``, has no ``end_header``, or declares
            more vertices or faces than the file holds; a file the scan names that
            :func:`~nphm_core.scans.scan_assets.read_scan_asset` refuses.
    """
    path = Path(path)
    asset_root = path.parent if asset_root is None else Path(asset_root)
    mesh, assets = _read_mesh(_checked_file(path), asset_root)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    _check_geometry(path, vertices, faces)
    return _with_colour(path, Scan(vertices=vertices, faces=faces), mesh.visual, assets)


def load_observation(path: Path | str, asset_root: Path | None = None) -> Scan | np.ndarray:
    """A surface mesh as :func:`load_scan` reads it, or a point cloud's (N, 3) float64
    vertices (a PLY or OBJ with vertices and no faces).

    Raises:
        ScanError: as :func:`load_scan`, except for a file without faces.
    """
    path = Path(path)
    try:
        return load_scan(path, asset_root)
    except NoFacesError as error:
        not_finite = ~np.isfinite(error.points).all(axis=1)
        if not_finite.any():
            raise ScanError(f"{path}: {not_finite.sum()} of {len(error.points)} points have NaN or infinite coordinates") from None
        return error.points


def _checked_file(path: Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise ScanError(f"{path}: scan file not found")
    if path.suffix.lower() not in SCAN_SUFFIXES:
        raise ScanError(f"{path}: unsupported scan format '{path.suffix}' (expected .ply or .obj)")
    if path.stat().st_size == 0:
        raise ScanError(f"{path}: empty file (0 bytes)")
    return path


class NoFacesError(ScanError):
    """A scan file with vertices and no faces; ``points`` (N, 3) float64 holds them."""

    def __init__(self, message: str, points: np.ndarray):
        super().__init__(message)
        self.points = points


def save_scan(path: Path | str, scan: Scan) -> None:
    """Write ``scan`` as a binary PLY with vertex colours (atomically).

    A textured scan without vertex colours is baked first
    (:func:`bake_texture_to_vertex_colors`); an uncoloured scan is written without colours.
    """
    if scan.vertex_colors is None and scan.texture is not None:
        scan = bake_texture_to_vertex_colors(scan)
    mesh = trimesh.Trimesh(vertices=scan.vertices, faces=scan.faces, vertex_colors=scan.vertex_colors, process=False)
    write_bytes(path, trimesh.exchange.ply.export_ply(mesh, encoding="binary"))


def submesh(scan: Scan, keep: np.ndarray) -> Scan:
    """The part of ``scan`` on (N,) bool ``keep`` vertices: the faces whose three vertices
    are kept, and the kept vertices they use, in their order, with their colours and uv."""
    faces = scan.faces[keep[scan.faces].all(axis=1)]
    used = np.zeros(len(scan.vertices), dtype=bool)
    used[faces.ravel()] = True
    new_index = np.cumsum(used) - 1
    return dataclasses.replace(
        scan,
        vertices=scan.vertices[used],
        faces=new_index[faces],
        vertex_colors=None if scan.vertex_colors is None else scan.vertex_colors[used],
        uv=None if scan.uv is None else scan.uv[used],
    )


def bake_texture_to_vertex_colors(scan: Scan) -> Scan:
    """A copy of ``scan`` whose vertex colours are its texture sampled (bilinearly) at each
    vertex's uv; the copy has no uv and no texture.

    Raises:
        ValueError: the scan has no texture or no uv.
    """
    if scan.texture is None or scan.uv is None:
        raise ValueError("scan has no texture and uv to bake into vertex colours")
    colors = sample_texture_bilinear(scan.texture, scan.uv)
    return dataclasses.replace(scan, vertex_colors=colors, uv=None, texture=None)


def sample_texture_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup.

    Args:
        texture: (H, W, 3) uint8 image, row 0 at the top.
        uv: (N, 2) float64 texture coordinates in [0, 1], v = 0 at the image's bottom;
            texel centres sit at ((i + 0.5) / W, 1 - (j + 0.5) / H); coordinates outside
            the image take the colour of its edge.

    Returns:
        (N, 3) uint8 colours.
    """
    height, width = texture.shape[:2]
    column = np.clip(uv[:, 0] * width - 0.5, 0.0, width - 1)
    row = np.clip((1.0 - uv[:, 1]) * height - 0.5, 0.0, height - 1)
    column0, row0 = np.floor(column).astype(np.int64), np.floor(row).astype(np.int64)
    column1, row1 = np.minimum(column0 + 1, width - 1), np.minimum(row0 + 1, height - 1)
    across, down = (column - column0)[:, None], (row - row0)[:, None]
    # index before converting so that a large texture is never copied as floats
    top = texture[row0, column0] * (1.0 - across) + texture[row0, column1] * across
    bottom = texture[row1, column0] * (1.0 - across) + texture[row1, column1] * across
    return np.rint(top * (1.0 - down) + bottom * down).clip(0, 255).astype(np.uint8)


class _AssetResolver(trimesh.resolvers.FilePathResolver):
    """trimesh's file resolver, reading only what :func:`read_scan_asset` allows.

    trimesh catches every error its resolver raises while it reads materials (and reads
    the scan without them), so a refusal is also kept in ``refusals`` for the loader to
    raise; ``read`` keeps each file read, by the name trimesh asked for.
    """

    def __init__(self, source: Path, root: Path):
        super().__init__(str(source))
        self.source, self.root = source, root
        self.read: dict[str, bytes] = {}
        self.refusals: list[str] = []

    def get(self, name: str) -> bytes:
        try:
            data = read_scan_asset(self.source, name, Path(self.parent), self.root)
        except ScanError as error:
            self.refusals.append(str(error))
            raise
        if data is None:
            raise FileNotFoundError(name)
        self.read[name] = data
        return data


def ply_header(path: Path) -> list[str]:
    """The header lines of the PLY at ``path``, ``ply`` up to before ``end_header``.

    Raises:
        ScanError: the file does not start with ``ply``, or has no ``end_header`` line in
            its first :data:`PLY_HEADER_BYTES` (trimesh's reader would misreport both).
    """
    with open(path, "rb") as handle:
        start = handle.read(PLY_HEADER_BYTES)
    lines = start.decode("ascii", errors="replace").splitlines()
    if not lines or lines[0].strip() != "ply":
        raise ScanError(f"{path}: not a PLY file (it does not start with a 'ply' line)")
    for index, line in enumerate(lines):
        if line.strip() == "end_header":
            return lines[:index]
    raise ScanError(f"{path}: PLY header without an 'end_header' line in its first {PLY_HEADER_BYTES} bytes")


def _read_mesh(path: Path, asset_root: Path) -> tuple[trimesh.Trimesh, _AssetResolver]:
    """Load ``path`` as one mesh (what ``trimesh.load(force='mesh')`` does, keeping the
    scene so that a point cloud can be told from an empty file)."""
    header = ply_header(path) if path.suffix.lower() == ".ply" else None
    assets = _AssetResolver(path, asset_root)
    # PLY textures are read here, not by trimesh, which substitutes a placeholder image
    # for a missing one
    options = {"skip_materials": True} if path.suffix.lower() == ".ply" else {}
    try:
        if path.suffix.lower() == ".ply":
            # PLY holds one mesh: its reader alone is ~20x faster than a scene at 1.5M vertices.
            with open(path, "rb") as handle:
                loaded = trimesh.exchange.ply.load_ply(handle, **options)
            _check_ply_counts(path, header, loaded)
            geometry = trimesh.Trimesh(**loaded, process=False) if len(loaded.get("faces", ())) else trimesh.PointCloud(loaded["vertices"])
            scene = trimesh.Scene(geometry)
            mesh = geometry if isinstance(geometry, trimesh.Trimesh) else None
        else:
            scene = trimesh.load_scene(str(path), process=False, resolver=assets, **options)
            surfaces = [geometry for geometry in scene.geometry.values() if isinstance(geometry, trimesh.Trimesh)]
            mesh = scene.to_mesh() if surfaces else None
    except ScanError:
        raise
    except IndexError as error:
        raise ScanError(f"{path}: faces index vertices that do not exist ({type(error).__name__}: {one_line(error)})") from error
    except Exception as error:  # trimesh's readers raise many types on malformed input
        raise ScanError(f"{path}: unreadable mesh file ({type(error).__name__}: {one_line(error)})") from error
    if assets.refusals:
        raise ScanError(assets.refusals[0])
    if mesh is None or len(mesh.faces) == 0:
        point_count = sum(len(getattr(geometry, "vertices", ())) for geometry in scene.geometry.values())
        if point_count == 0:
            raise ScanError(f"{path}: empty scan, no vertices")
        points = np.concatenate([np.asarray(getattr(g, "vertices", np.zeros((0, 3))), np.float64).reshape(-1, 3) for g in scene.geometry.values()])
        raise NoFacesError(f"{path}: no faces, {point_count} points only (a point cloud or polylines, not a surface mesh)", points)
    return mesh, assets


_PLY_ELEMENT = re.compile(r"^\s*element\s+(\w+)\s+(\d+)\s*$")


def _check_ply_counts(path: Path, header: list[str], loaded: dict) -> None:
    """Raise ScanError when the PLY holds fewer vertices or faces than its header declares
    (trimesh's ASCII reader returns what rows it finds: a cut file reads as a smaller mesh).
    Polygons are split into triangles, so a whole file has at least as many as declared."""
    declared = {found[1]: int(found[2]) for line in header if (found := _PLY_ELEMENT.match(line))}
    for element, key in (("vertex", "vertices"), ("face", "faces")):
        held = len(loaded.get(key, ()))
        if element in declared and held < declared[element]:
            raise ScanError(f"{path}: its header declares {declared[element]} {key}, the file holds {held} (cut short?)")


def _check_geometry(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Raise ScanError unless the vertices are finite and the faces index them and span an area."""
    if len(vertices) == 0:
        raise ScanError(f"{path}: empty scan, no vertices")
    not_finite = ~np.isfinite(vertices).all(axis=1)
    if not_finite.any():
        raise ScanError(f"{path}: {not_finite.sum()} of {len(vertices)} vertices have NaN or infinite coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ScanError(
            f"{path}: faces index vertices {faces.min()}..{faces.max()} but there are {len(vertices)} vertices"
        )
    if not _any_face_has_area(vertices, faces[:10000]) and not _any_face_has_area(vertices, faces):
        raise ScanError(f"{path}: all {len(faces)} faces have zero area, no surface")


def _any_face_has_area(vertices: np.ndarray, faces: np.ndarray) -> bool:
    corners = vertices[faces]
    return bool((np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1) > 0).any())


def _with_colour(path: Path, scan: Scan, visual: trimesh.visual.base.Visuals, assets: _AssetResolver) -> Scan:
    """``scan`` with the colour the file carries: vertex colours, face colours averaged
    onto vertices, or uv and texture image."""
    if visual.kind in ("vertex", "face"):
        return dataclasses.replace(scan, vertex_colors=np.asarray(visual.vertex_colors, dtype=np.uint8)[:, :3].copy())
    if visual.kind != "texture":
        return scan
    uv = None if visual.uv is None else np.asarray(visual.uv, dtype=np.float64)
    if uv is None or uv.shape != (len(scan.vertices), 2):
        log.warning("%s: texture without one uv per vertex; the scan has no colour", path)
        return scan
    texture = _ply_texture(path, assets.root) if path.suffix.lower() == ".ply" else _obj_texture(path, visual.material, assets)
    return dataclasses.replace(scan, uv=uv, texture=texture)


def _ply_texture(path: Path, asset_root: Path) -> np.ndarray | None:
    """(H, W, 3) uint8 image named by the PLY header's TextureFile comment, or None (warned)."""
    name = next(iter(ply_texture_names(path)), None)
    if name is None:
        log.warning("%s: texture coordinates but no 'comment TextureFile' line; the scan has no colour", path)
        return None
    data = read_scan_asset(path, name, path.parent, asset_root)
    if data is None:
        log.warning("%s: texture image %s not found; the scan has no colour", path, path.parent / name)
        return None
    try:
        with PIL.Image.open(io.BytesIO(data)) as image:
            return _rgb_array(image)
    except OSError as error:
        log.warning("%s: texture image %s unreadable (%s); the scan has no colour", path, path.parent / name, f"{type(error).__name__}: {one_line(error)}")
        return None


def ply_texture_names(path: Path) -> list[str]:
    """The names in the PLY header's ``comment TextureFile <name>`` (or ``obj_info``) lines.

    Raises:
        ScanError: as :func:`ply_header`.
    """
    names = []
    for line in ply_header(path):
        words = line.strip().split(maxsplit=2)
        if len(words) == 3 and words[0] in ("comment", "obj_info") and words[1].lower() == PLY_TEXTURE_FILE_KEYWORD:
            names.append(words[2])
    return names


def _obj_texture(path: Path, material: trimesh.visual.material.Material, assets: _AssetResolver) -> np.ndarray | None:
    """(H, W, 3) uint8 texture of the OBJ's material, or None (warned).

    trimesh gives a material without a material library a placeholder image, so an image
    only counts when an MTL file was actually read.
    """
    read_material_library = any(name.lower().endswith(MATERIAL_SUFFIX) for name in assets.read)
    if isinstance(material, trimesh.visual.material.PBRMaterial):
        image = material.baseColorTexture
    else:
        image = getattr(material, "image", None)
    if not read_material_library:
        log.warning("%s: texture coordinates but no material library (.mtl) beside it; the scan has no colour", path)
        return None
    if image is None:
        named = _mtl_texture_names(path, assets)
        missing = [name for name in named if not (path.parent / name).exists()]
        if missing:
            log.warning("%s: its material names the texture %s, which is not beside it; the scan has no colour", path, ", ".join(missing))
        elif named:
            log.warning("%s: its texture image %s could not be decoded; the scan has no colour", path, ", ".join(named))
        else:
            log.warning("%s: its material library names no texture image (map_Kd); the scan has no colour", path)
        return None
    try:
        return _rgb_array(image)
    except OSError as error:
        log.warning("%s: texture image unreadable (%s); the scan has no colour", path, f"{type(error).__name__}: {one_line(error)}")
        return None


def _mtl_texture_names(path: Path, assets: _AssetResolver) -> list[str]:
    """The image files the ``map_Kd`` lines of the material libraries read for ``path`` name."""
    names = []
    for library, data in assets.read.items():
        if library.lower().endswith(MATERIAL_SUFFIX):
            for line in data.decode("utf-8", errors="replace").splitlines():
                parts = line.split()
                if len(parts) >= 2 and parts[0].lower() == "map_kd":
                    names.append(parts[-1])
    return names


def _rgb_array(image: PIL.Image.Image) -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of a PIL image (alpha dropped, palettes expanded)."""
    return np.array(image.convert("RGB"), dtype=np.uint8)


