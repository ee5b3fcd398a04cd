"""Tests of nphm_core.scans.scan_io: round trips of coloured, textured and plain scans, and one-line
ScanErrors for broken files. Every mesh is built here, in a temporary folder."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from nphm_core.pipeline.errors import ScanError
from nphm_core.scans.scan_io import (
    Scan,
    bake_texture_to_vertex_colors,
    load_observation,
    load_scan,
    sample_texture_bilinear,
    save_scan,
)

TEXTURE_SIZE = 8


def _sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=2, radius=0.1)


def _texture() -> np.ndarray:
    """(8, 8, 3) uint8 image with distinct texels."""
    return np.random.default_rng(0).integers(0, 256, size=(TEXTURE_SIZE, TEXTURE_SIZE, 3), dtype=np.uint8)


def _texel_centre_uv(num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) uv at texel centres and the (N, 2) (row, column) of those texels."""
    index = np.arange(num_vertices)
    column, row = index % TEXTURE_SIZE, (index // TEXTURE_SIZE) % TEXTURE_SIZE
    uv = np.stack([(column + 0.5) / TEXTURE_SIZE, 1.0 - (row + 0.5) / TEXTURE_SIZE], axis=1)
    return uv, np.stack([row, column], axis=1)


def _write_ascii_ply(
    path: Path,
    vertices: np.ndarray,
    faces: np.ndarray | None,
    vertex_properties: dict[str, np.ndarray] | None = None,
    comments: tuple[str, ...] = (),
) -> Path:
    """An ASCII PLY with float x y z, extra float vertex properties and triangle faces."""
    vertex_properties = vertex_properties or {}
    header = ["ply", "format ascii 1.0", *(f"comment {comment}" for comment in comments)]
    header += [f"element vertex {len(vertices)}", "property float x", "property float y", "property float z"]
    header += [f"property float {name}" for name in vertex_properties]
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    columns = np.column_stack([vertices, *vertex_properties.values()])
    rows = [" ".join(repr(float(value)) for value in row) for row in columns]
    if faces is not None:
        rows += ["3 " + " ".join(str(int(index)) for index in face) for face in faces]
    path.write_text("\n".join(header + rows) + "\n")
    return path


def _write_obj(
    path: Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray | None = None,
    material_library: str | None = None,
) -> Path:
    """An OBJ with ``v`` (and ``vt``) lines and 1-based ``f`` lines, ``f v/vt`` when uv is given."""
    lines = [f"mtllib {material_library}", "usemtl skin"] if material_library else []
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices]
    if uv is None:
        lines += ["f " + " ".join(str(index + 1) for index in face) for face in faces]
    else:
        lines += [f"vt {u!r} {v!r}" for u, v in uv]
        lines += ["f " + " ".join(f"{index + 1}/{index + 1}" for index in face) for face in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _write_textured_obj(folder: Path, image_name: str = "skin.png") -> tuple[Path, np.ndarray, np.ndarray]:
    """OBJ + MTL + PNG of a sphere whose uv sit at texel centres; returns (obj, uv, texture)."""
    sphere = _sphere()
    uv, _ = _texel_centre_uv(len(sphere.vertices))
    texture = _texture()
    Image.fromarray(texture).save(folder / image_name)
    (folder / "skin.mtl").write_text(f"newmtl skin\nKd 1 1 1\nmap_Kd {image_name}\n")
    obj_path = _write_obj(folder / "head.obj", sphere.vertices, sphere.faces, uv, material_library="skin.mtl")
    return obj_path, uv, texture


def _expected_texel_colours(num_vertices: int, texture: np.ndarray) -> np.ndarray:
    _, texels = _texel_centre_uv(num_vertices)
    return texture[texels[:, 0], texels[:, 1]]


def test_ply_with_vertex_colours_round_trips(tmp_path):
    sphere = _sphere()
    colours = np.random.default_rng(1).integers(0, 256, size=(len(sphere.vertices), 3), dtype=np.uint8)
    scan = Scan(vertices=sphere.vertices.copy(), faces=sphere.faces.astype(np.int64), vertex_colors=colours)
    save_scan(tmp_path / "scan.ply", scan)
    loaded = load_scan(tmp_path / "scan.ply")
    np.testing.assert_allclose(loaded.vertices, scan.vertices, rtol=1e-6)  # PLY stores float32
    np.testing.assert_array_equal(loaded.faces, scan.faces)
    np.testing.assert_array_equal(loaded.vertex_colors, colours)
    assert loaded.vertices.dtype == np.float64 and loaded.faces.dtype == np.int64
    assert loaded.vertex_colors.dtype == np.uint8 and loaded.uv is None and loaded.texture is None


def test_save_writes_binary_ply_and_leaves_no_temporary_file(tmp_path):
    sphere = _sphere()
    save_scan(tmp_path / "out" / "scan.ply", Scan(vertices=sphere.vertices, faces=sphere.faces))
    assert (tmp_path / "out" / "scan.ply").read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert [path.name for path in (tmp_path / "out").iterdir()] == ["scan.ply"]


def test_obj_with_mtl_and_png_texture_loads_and_bakes(tmp_path):
    obj_path, uv, texture = _write_textured_obj(tmp_path)
    sphere = _sphere()
    scan = load_scan(obj_path)
    np.testing.assert_allclose(scan.vertices, sphere.vertices)  # file order kept
    np.testing.assert_array_equal(scan.faces, sphere.faces)
    np.testing.assert_allclose(scan.uv, uv, atol=1e-9)
    np.testing.assert_array_equal(scan.texture, texture)
    assert scan.vertex_colors is None

    save_scan(tmp_path / "baked.ply", scan)
    baked = load_scan(tmp_path / "baked.ply")
    np.testing.assert_array_equal(baked.vertex_colors, _expected_texel_colours(len(sphere.vertices), texture))
    assert baked.texture is None and baked.uv is None


@pytest.mark.parametrize("uv_names", [("texture_u", "texture_v"), ("s", "t")])
def test_ply_with_texture_coordinates_and_texture_file_comment(tmp_path, uv_names):
    sphere = _sphere()
    uv, _ = _texel_centre_uv(len(sphere.vertices))
    texture = _texture()
    Image.fromarray(texture).save(tmp_path / "albedo.png")
    properties = {uv_names[0]: uv[:, 0], uv_names[1]: uv[:, 1]}
    comments = ("TextureFile albedo.png",)
    path = _write_ascii_ply(tmp_path / "scan.ply", sphere.vertices, sphere.faces, properties, comments)
    scan = load_scan(path)
    np.testing.assert_allclose(scan.vertices, sphere.vertices, rtol=1e-6)
    np.testing.assert_array_equal(scan.faces, sphere.faces)
    np.testing.assert_allclose(scan.uv, uv, atol=1e-6)
    np.testing.assert_array_equal(scan.texture, texture)
    baked = bake_texture_to_vertex_colors(scan)
    np.testing.assert_array_equal(baked.vertex_colors, _expected_texel_colours(len(sphere.vertices), texture))


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_uncoloured_scan_round_trips(tmp_path, suffix):
    sphere = _sphere()
    if suffix == ".ply":
        path = _write_ascii_ply(tmp_path / "plain.ply", sphere.vertices, sphere.faces)
    else:
        path = _write_obj(tmp_path / "plain.obj", sphere.vertices, sphere.faces)
    scan = load_scan(path)
    assert scan.vertex_colors is None and scan.uv is None and scan.texture is None
    save_scan(tmp_path / "again.ply", scan)
    again = load_scan(tmp_path / "again.ply")
    np.testing.assert_allclose(again.vertices, sphere.vertices, rtol=1e-6)
    np.testing.assert_array_equal(again.faces, sphere.faces)
    assert again.vertex_colors is None


def test_obj_quads_are_split_into_triangles(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    scan = load_scan(path)
    assert scan.faces.shape == (2, 3)
    assert set(scan.faces.ravel()) == {0, 1, 2, 3}


def test_missing_obj_texture_image_warns_and_leaves_scan_uncoloured(tmp_path, caplog):
    obj_path, _, _ = _write_textured_obj(tmp_path)
    (tmp_path / "skin.png").unlink()
    with caplog.at_level(logging.WARNING, logger="nphm_core.scans.scan_io"):
        scan = load_scan(obj_path)
    assert scan.texture is None and scan.vertex_colors is None
    messages = [record.getMessage() for record in caplog.records if record.name == "nphm_core.scans.scan_io"]
    assert any("head.obj" in message and "skin.png" in message and "not beside it" in message for message in messages)


def test_an_obj_texture_that_cannot_be_decoded_is_named_as_such(tmp_path, caplog):
    obj_path, _, _ = _write_textured_obj(tmp_path)
    (tmp_path / "skin.png").write_bytes(b"not an image at all")
    with caplog.at_level(logging.WARNING, logger="nphm_core.scans.scan_io"):
        scan = load_scan(obj_path)
    assert scan.texture is None and scan.vertex_colors is None
    messages = [record.getMessage() for record in caplog.records if record.name == "nphm_core.scans.scan_io"]
    assert any("skin.png could not be decoded" in message for message in messages), messages


def test_a_textured_ply_loads_from_a_path_given_as_text(tmp_path):
    sphere = _sphere()
    uv, _ = _texel_centre_uv(len(sphere.vertices))
    Image.fromarray(_texture()).save(tmp_path / "skin.png")
    properties = {"texture_u": uv[:, 0], "texture_v": uv[:, 1]}
    path = _write_ascii_ply(tmp_path / "scan.ply", sphere.vertices, sphere.faces, properties, ("TextureFile skin.png",))
    np.testing.assert_array_equal(load_scan(str(path)).texture, _texture())


def test_obj_without_material_library_gets_no_placeholder_texture(tmp_path, caplog):
    sphere = _sphere()
    uv, _ = _texel_centre_uv(len(sphere.vertices))
    path = _write_obj(tmp_path / "head.obj", sphere.vertices, sphere.faces, uv, material_library="absent.mtl")
    with caplog.at_level(logging.WARNING, logger="nphm_core.scans.scan_io"):
        scan = load_scan(path)
    assert scan.texture is None and scan.vertex_colors is None


def test_missing_ply_texture_image_warns_and_leaves_scan_uncoloured(tmp_path, caplog):
    sphere = _sphere()
    uv, _ = _texel_centre_uv(len(sphere.vertices))
    properties = {"texture_u": uv[:, 0], "texture_v": uv[:, 1]}
    path = _write_ascii_ply(tmp_path / "scan.ply", sphere.vertices, sphere.faces, properties, ("TextureFile gone.png",))
    with caplog.at_level(logging.WARNING, logger="nphm_core.scans.scan_io"):
        scan = load_scan(path)
    assert scan.texture is None and scan.vertex_colors is None
    messages = [record.getMessage() for record in caplog.records if record.name == "nphm_core.scans.scan_io"]
    assert any("gone.png" in message and "scan.ply" in message for message in messages)


def test_bilinear_sampling_interpolates_between_texel_centres():
    texture = np.zeros((2, 2, 3), dtype=np.uint8)
    texture[0, 0] = (0, 0, 0)
    texture[0, 1] = (200, 100, 50)
    texture[1, 0] = (100, 100, 100)
    texture[1, 1] = (255, 255, 255)
    uv = np.array([
        [0.25, 0.75],  # centre of the top-left texel
        [0.5, 0.75],  # halfway along the top row
        [0.5, 0.5],  # the middle of all four
        [-1.0, 2.0],  # outside: clamped to the top-left texel
    ])
    colours = sample_texture_bilinear(texture, uv)
    np.testing.assert_array_equal(colours, [[0, 0, 0], [100, 50, 25], [139, 114, 101], [0, 0, 0]])


def test_bake_without_texture_is_a_value_error():
    sphere = _sphere()
    with pytest.raises(ValueError):
        bake_texture_to_vertex_colors(Scan(vertices=sphere.vertices, faces=sphere.faces))


def _missing(folder: Path) -> Path:
    return folder / "missing.ply"


def _garbage_ply(folder: Path) -> Path:
    path = folder / "garbage.ply"
    path.write_bytes(np.random.default_rng(2).integers(0, 256, size=600, dtype=np.uint8).tobytes())
    return path


def _garbage_obj(folder: Path) -> Path:
    path = folder / "garbage.obj"
    path.write_bytes(np.random.default_rng(3).integers(0, 256, size=600, dtype=np.uint8).tobytes())
    return path


def _truncated_binary_ply(folder: Path) -> Path:
    payload = trimesh.exchange.ply.export_ply(_sphere(), encoding="binary")
    path = folder / "truncated.ply"
    path.write_bytes(payload[: len(payload) * 2 // 3])
    return path


def _empty_ply(folder: Path) -> Path:
    path = folder / "empty.ply"
    path.write_bytes(b"")
    return path


def _empty_obj(folder: Path) -> Path:
    path = folder / "empty.obj"
    path.write_text("# nothing here\n")
    return path


def _header_only_ply(folder: Path) -> Path:
    return _write_ascii_ply(folder / "novertices.ply", np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))


def _point_cloud_ply(folder: Path) -> Path:
    return _write_ascii_ply(folder / "points.ply", _sphere().vertices, None)


def _polyline_obj(folder: Path) -> Path:
    path = folder / "polyline.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nl 1 2 3\n")
    return path


def _nan_ply(folder: Path) -> Path:
    sphere = _sphere()
    vertices = sphere.vertices.copy()
    vertices[5, 1] = np.nan
    return _write_ascii_ply(folder / "nan.ply", vertices, sphere.faces)


def _inf_obj(folder: Path) -> Path:
    sphere = _sphere()
    vertices = sphere.vertices.copy()
    vertices[7, 2] = np.inf
    return _write_obj(folder / "inf.obj", vertices, sphere.faces)


def _out_of_range_ply(folder: Path) -> Path:
    sphere = _sphere()
    faces = sphere.faces.copy()
    faces[3, 1] = len(sphere.vertices) + 10
    return _write_ascii_ply(folder / "badindex.ply", sphere.vertices, faces)


def _out_of_range_obj(folder: Path) -> Path:
    sphere = _sphere()
    faces = sphere.faces.copy()
    faces[3, 1] = len(sphere.vertices) + 10
    return _write_obj(folder / "badindex.obj", sphere.vertices, faces)


def _zero_area_obj(folder: Path) -> Path:
    path = folder / "flat.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 1 2\n")
    return path


def _ply_without_end_header(folder: Path) -> Path:
    path = folder / "noend.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n\x00\x13garbage")
    return path


def _cut_ascii_ply(folder: Path) -> Path:
    path = _write_ascii_ply(folder / "cut.ply", _sphere().vertices, _sphere().faces)
    path.write_text("\n".join(path.read_text().splitlines()[:-200]) + "\n")
    return path


def _more_vertices_declared_than_held(folder: Path) -> Path:
    path = _write_ascii_ply(folder / "declared.ply", _sphere().vertices, _sphere().faces)
    path.write_text(path.read_text().replace(f"element vertex {len(_sphere().vertices)}\n", "element vertex 1000000000000\n"))
    return path


def _not_a_ply(folder: Path) -> Path:
    path = folder / "notply.ply"
    path.write_text("solid head\nendsolid head\n")
    return path


def _unsupported_suffix(folder: Path) -> Path:
    path = folder / "scan.stl"
    path.write_bytes(trimesh.exchange.stl.export_stl(_sphere()))
    return path


BAD_INPUTS = [
    _missing, _garbage_ply, _garbage_obj, _truncated_binary_ply, _empty_ply, _empty_obj, _header_only_ply,
    _point_cloud_ply, _polyline_obj, _nan_ply, _inf_obj, _out_of_range_ply, _out_of_range_obj, _zero_area_obj,
    _ply_without_end_header, _not_a_ply, _cut_ascii_ply, _more_vertices_declared_than_held, _unsupported_suffix,
]


@pytest.mark.parametrize("make_bad_file", BAD_INPUTS, ids=lambda make: make.__name__.lstrip("_"))
def test_bad_input_is_a_one_line_scan_error_naming_the_file(tmp_path, make_bad_file):
    path = make_bad_file(tmp_path)
    with pytest.raises(ScanError) as caught:
        load_scan(path)
    message = str(caught.value)
    assert path.name in message
    assert "\n" not in message and message.strip() == message


@pytest.mark.parametrize(
    ("make_bad_file", "problem"),
    [
        (_missing, "not found"),
        (_point_cloud_ply, "no faces"),
        (_polyline_obj, "no faces"),
        (_nan_ply, "NaN or infinite"),
        (_inf_obj, "NaN or infinite"),
        (_out_of_range_ply, "faces index"),
        (_out_of_range_obj, "faces index"),
        (_empty_ply, "empty"),
        (_empty_obj, "empty"),
        (_zero_area_obj, "zero area"),
        (_truncated_binary_ply, "unreadable"),
        (_ply_without_end_header, "without an 'end_header' line"),
        (_not_a_ply, "not a PLY file"),
        (_cut_ascii_ply, "its header declares 320 faces, the file holds 120"),
        (_more_vertices_declared_than_held, "declares 1000000000000 vertices, the file holds"),
    ],
    ids=lambda value: value.__name__.lstrip("_") if callable(value) else value,
)
def test_scan_error_says_what_is_wrong(tmp_path, make_bad_file, problem):
    with pytest.raises(ScanError, match=problem):
        load_scan(make_bad_file(tmp_path))


def test_an_observation_file_is_a_scan_or_a_point_clouds_points(tmp_path):
    cloud = load_observation(_point_cloud_ply(tmp_path))
    np.testing.assert_allclose(cloud, _sphere().vertices, atol=1e-6)
    mesh_path = tmp_path / "mesh.ply"
    save_scan(mesh_path, Scan(vertices=np.asarray(_sphere().vertices), faces=np.asarray(_sphere().faces)))
    assert isinstance(load_observation(mesh_path), Scan)
    with pytest.raises(ScanError, match="empty file"):
        (tmp_path / "empty.ply").write_bytes(b"")
        load_observation(tmp_path / "empty.ply")
