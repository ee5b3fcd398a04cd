"""What :meth:`HeadModel.fit` takes: point clouds, meshes and depth maps of a person.

A point cloud is fitted as it is and needs its landmarks or a similarity to reach the
canonical frame. A mesh (or a depth map, triangulated over its pixel grid) can find its
own landmarks: the front half renders it, detects the face and back-projects, as the
pipeline's stages do to a scan.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import trimesh

from nphm_core.pipeline.errors import ParamsError, ScanError, one_line
from nphm_core.scans.render import Camera
from nphm_core.scans.scan_cleanup import clean_scan
from nphm_core.scans.scan_io import SCAN_SUFFIXES, Scan, load_observation


@dataclasses.dataclass
class DepthMap:
    """A depth map with its camera, and optionally the colour image seen with it.

    Attributes:
        depth: (H, W) float depth along the optical axis, 0 or NaN where nothing was seen,
            in the observation's units.
        camera: intrinsics K and pose (``x_cam = R x + t``; identity R and zero t keep
            the points in the camera frame).
        rgb: (H, W, 3) uint8 colours of the same pixels, or None.
    """

    depth: np.ndarray
    camera: Camera
    rgb: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.depth = np.asarray(self.depth, dtype=np.float64)
        if self.depth.shape != (self.camera.height, self.camera.width):
            raise ValueError(f"depth is {self.depth.shape}, the camera's image is {(self.camera.height, self.camera.width)}")
        if self.rgb is not None and np.asarray(self.rgb).shape != (*self.depth.shape, 3):
            raise ValueError(f"rgb is {np.asarray(self.rgb).shape}, expected {(*self.depth.shape, 3)}")

    def valid(self) -> np.ndarray:
        """(H, W) bool, pixels that saw something."""
        return np.nan_to_num(self.depth) > 0

    def points(self) -> np.ndarray:
        """(N, 3) float64 points of the valid pixels, in the frame the camera maps from."""
        rows, cols = np.nonzero(self.valid())
        rays = self.camera.pixel_rays(np.column_stack([cols, rows]).astype(np.float64))
        return self.camera.centre + rays * self.depth[rows, cols, None]

    def mesh(self, max_jump: float = 0.05) -> Scan:
        """The valid pixels triangulated over the image grid (two triangles per 2 x 2 block
        of valid pixels), with the colours when given.

        A triangle is left out where its depths differ by more than ``max_jump`` times
        its nearest depth: it would bridge a silhouette (the chin over the neck, the head's
        outline over the background).
        """
        valid = self.valid()
        index = np.full(valid.shape, -1, dtype=np.int64)
        index[valid] = np.arange(int(valid.sum()))
        corners = [index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]]
        depth = np.where(valid, self.depth, 0.0)
        flat = depth[valid]
        triangles = []
        for a, b, c in ((0, 2, 1), (1, 2, 3)):
            ids = np.stack([corners[a], corners[b], corners[c]], axis=-1).reshape(-1, 3)
            ids = ids[(ids >= 0).all(axis=1)]
            values = flat[ids]
            near = values.min(axis=1)
            triangles.append(ids[values.max(axis=1) - near <= max_jump * near])
        faces = np.concatenate(triangles) if triangles else np.zeros((0, 3), np.int64)
        colours = None if self.rgb is None else np.asarray(self.rgb, dtype=np.uint8)[valid]
        return Scan(vertices=self.points(), faces=faces, vertex_colors=colours)


Observation = np.ndarray | trimesh.Trimesh | Scan | DepthMap
"""(N, 3) points, a mesh (trimesh or :class:`Scan`), or a :class:`DepthMap`."""


def as_scan(observation: Observation) -> Scan | None:
    """The observation as a mesh the front half can render, or None for a point cloud. A
    mesh loses what no scanner of the head gives, as a folder scan does at ``acquire``
    (:func:`~nphm_core.scans.scan_cleanup.clean_scan`: loose vertices, the room around the
    head, a rig's teeth and eyeballs)."""
    if isinstance(observation, DepthMap):
        return observation.mesh()
    if isinstance(observation, Scan):
        return _cleaned(observation)
    if isinstance(observation, trimesh.Trimesh):
        colours = None
        visual = observation.visual
        if getattr(visual, "kind", None) == "texture":
            visual = visual.to_color()  # the texture sampled at the vertices
        if getattr(visual, "kind", None) == "vertex":
            colours = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
        return _cleaned(Scan(vertices=np.asarray(observation.vertices, np.float64), faces=np.asarray(observation.faces, np.int64), vertex_colors=colours))
    return None


def _cleaned(scan: Scan) -> Scan:
    if len(scan.faces) == 0:
        return scan
    return clean_scan(scan, interior="drop", clutter="drop", source="the observation")[0]


def observation_points(observation: Observation, count: int, seed: int) -> np.ndarray:
    """(M, 3) float64 points to fit: a cloud's points, a depth map's pixels, or ``count``
    area-uniform samples of a mesh's surface (seeded; cleaned by :func:`as_scan`); clouds
    and depth maps of more than ``count`` points are subsampled to ``count``."""
    is_mesh = isinstance(observation, (Scan, trimesh.Trimesh))
    return sample_points(as_scan(observation) if is_mesh else observation, count, seed)


def sample_points(observation: Observation, count: int, seed: int) -> np.ndarray:
    """:func:`observation_points` of an observation whose mesh, if it is one, is already a
    cleaned :class:`Scan` (from :func:`as_scan`): it is sampled as it is."""
    rng = np.random.default_rng(seed)
    if isinstance(observation, DepthMap):
        points = observation.points()
    elif isinstance(observation, Scan):
        if len(observation.faces) == 0:
            points = np.asarray(observation.vertices, dtype=np.float64)
        else:
            mesh = trimesh.Trimesh(observation.vertices, observation.faces, process=False)
            points = np.asarray(trimesh.sample.sample_surface(mesh, count, seed=int(rng.integers(2**31)))[0])
    else:
        points = np.asarray(observation, dtype=np.float64)
        if points.ndim != 2 or points.shape[1:] != (3,):
            raise ValueError(f"a point cloud must be (N, 3), got {points.shape}")
    if len(points) > count:
        points = points[np.sort(rng.choice(len(points), size=count, replace=False))]
    return points


OBSERVATION_SUFFIXES = (*SCAN_SUFFIXES, ".npy")
"""The files :func:`read_observation` reads: meshes and point clouds as :mod:`~nphm_core.scans.scan_io` does, and (N, 3) ``.npy`` points."""


def observation_files(paths: list[Path]) -> list[Path]:
    """The observation files of one person: the files given, or the observation files of
    one folder by name.

    Raises:
        ParamsError: a folder without observation files, a missing file, an unsupported format.
    """
    if len(paths) == 1 and paths[0].is_dir():
        files = sorted(path for path in paths[0].iterdir() if path.suffix.lower() in OBSERVATION_SUFFIXES)
        if not files:
            nested = sorted(path for path in paths[0].glob("*/*") if path.suffix.lower() in OBSERVATION_SUFFIXES)
            hint = f"; its subfolders hold some ({nested[0].relative_to(paths[0])}, ...): give those files" if nested else ""
            raise ParamsError(f"{paths[0]}: no scan files ({', '.join(OBSERVATION_SUFFIXES)}) directly in it{hint}")
        return files
    for path in paths:
        if path.exists() and not path.is_file():  # a FIFO or device would block a reader or never end
            raise ParamsError(f"{path}: not a regular file")
        if not path.is_file():
            raise ParamsError(f"{path}: no such scan file")
        if path.suffix.lower() not in OBSERVATION_SUFFIXES:
            raise ParamsError(f"{path}: unsupported format (expected {', '.join(OBSERVATION_SUFFIXES)})")
    return list(paths)


def read_observation(path: Path) -> Scan | np.ndarray:
    """A mesh as a :class:`Scan` (colours kept), a point cloud as (N, 3) float64 points.

    Raises:
        ScanError: unreadable, not a regular file, or ``.npy`` points that are not finite (N, 3).
    """
    if path.exists() and not path.is_file():  # a FIFO or device would block a reader or never end
        raise ScanError(f"{path}: not a regular file")
    if path.suffix.lower() != ".npy":
        return load_observation(path)  # the files it names are read only from its own folder
    try:
        points = np.asarray(np.load(path), dtype=np.float64)
    except (OSError, ValueError) as error:
        raise ScanError(f"{path}: cannot read points ({one_line(error)})") from None
    if points.ndim != 2 or points.shape[1] != 3 or not len(points):
        raise ScanError(f"{path}: expected (N, 3) points, got {points.shape}")
    if not np.isfinite(points).all():
        raise ScanError(f"{path}: {int((~np.isfinite(points)).any(axis=1).sum())} of {len(points)} points have NaN or infinite coordinates")
    return points
