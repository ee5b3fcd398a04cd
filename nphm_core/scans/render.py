"""Frontal pinhole renders of a scan by ray casting: colour, depth and the camera.

Camera convention: OpenCV (x right, y down, z forward); ``x_cam = R x_world + t``, pixel
``(u, v) = K x_cam / z`` with (0, 0) the centre of the top-left pixel. The frontal camera
sits on the scanner's +z axis looking down -z with +y up, so the subject's left (+x)
appears on the image's right, as in a photograph.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from pydantic import Field

from nphm_core.geometry.rasterise import ScreenFaces
from nphm_core.geometry.raycast import MeshRaycaster, RayHits
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.params import Section
from nphm_core.scans.scan_io import Scan, sample_texture_bilinear

BACKGROUND = np.array([96, 96, 96], dtype=np.uint8)
UNCOLOURED_ALBEDO = np.array([200.0, 200.0, 200.0])


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Attributes:
        intrinsics: (3, 3) K, pixels.
        rotation: (3, 3) world -> camera.
        translation: (3,) world -> camera, scan units.
        width, height: image size, px.
    """

    intrinsics: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    width: int
    height: int

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera position in the world frame."""
        return -self.rotation.T @ self.translation

    def pixel_rays(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 3) world-frame ray directions through (N, 2) pixel positions, scaled so the
        optical-axis component is 1 (a ray parameter is then depth)."""
        homogeneous = np.column_stack([pixels, np.ones(len(pixels))])
        return (np.linalg.inv(self.intrinsics) @ homogeneous.T).T @ self.rotation

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pixel positions and (N,) depths of (N, 3) world points."""
        cam = points @ self.rotation.T + self.translation
        pixels = cam @ self.intrinsics.T
        return pixels[:, :2] / pixels[:, 2:3], cam[:, 2]

    def to_json(self) -> dict:
        return {
            "convention": "opencv: x_cam = R x_world + t, pixel = K x_cam / z",
            "width": self.width,
            "height": self.height,
            "K": self.intrinsics.tolist(),
            "R": self.rotation.tolist(),
            "t": self.translation.tolist(),
        }

    @classmethod
    def from_json(cls, data: dict) -> Camera:
        return cls(np.array(data["K"]), np.array(data["R"]), np.array(data["t"]), int(data["width"]), int(data["height"]))

    def save(self, path: Path) -> None:
        write_json(path, self.to_json())

    @classmethod
    def load(cls, path: Path) -> Camera:
        return cls.from_json(json.loads(Path(path).read_text()))


def frontal_camera(vertices: np.ndarray, params: RenderParams) -> Camera:
    """Camera on the scanner's +z axis framing the scan's bounding sphere.

    Args:
        vertices: (N, 3) scan vertices, scanner frame, scan units (any).
        params: image size, field of view and margin.
    """
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    centre = 0.5 * (low + high)
    radius = 0.5 * np.linalg.norm(high - low) * 0.6  # the face, not the corners of the box
    half_fov = np.deg2rad(params.fov_deg) / 2.0
    distance = params.margin * radius / np.tan(half_fov) + (high[2] - centre[2])
    focal = 0.5 * params.height / np.tan(half_fov)
    intrinsics = np.array([[focal, 0.0, (params.width - 1) / 2.0], [0.0, focal, (params.height - 1) / 2.0], [0.0, 0.0, 1.0]])
    rotation = np.diag([1.0, -1.0, -1.0])
    position = centre + np.array([0.0, 0.0, distance])
    return Camera(intrinsics, rotation, -rotation @ position, params.width, params.height)


@dataclasses.dataclass
class Render:
    """rgb: (H, W, 3) uint8; depth: (H, W) float32 along the optical axis, scan units, 0 where empty."""

    rgb: np.ndarray
    depth: np.ndarray


def frame_hits(
    vertices: np.ndarray, faces: np.ndarray, camera: Camera, raycaster: MeshRaycaster | None = None
) -> tuple[RayHits, np.ndarray]:
    """The first hit behind each pixel centre, row-major, and the (H W, 3) pixel rays.

    Rasterised (:mod:`nphm_core.geometry.rasterise`: no scene to build for one view), or
    cast with ``raycaster`` when one is already built for this mesh (many views of it).
    """
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    rays = camera.pixel_rays(np.column_stack([u.ravel(), v.ravel()]).astype(np.float64))
    if raycaster is not None:
        return raycaster.cast(camera.centre[None], rays), rays
    return screen_faces(vertices, faces, camera).first_hits(), rays


def screen_faces(vertices: np.ndarray, faces: np.ndarray, camera: Camera) -> ScreenFaces:
    """The mesh's faces projected onto ``camera``'s image."""
    return ScreenFaces(vertices, faces, camera.intrinsics, camera.rotation, camera.translation, camera.width, camera.height)


def render_scan(
    scan: Scan, camera: Camera, shading: float, raycaster: MeshRaycaster | None = None, *, key_light_deg: float
) -> Render:
    """Render a scan: its vertex colours, its texture, or grey, times Lambert shading.

    Args:
        scan: the mesh (scanner frame).
        camera: the view.
        shading: 0 = flat colour, 1 = full Lambert shading with a light at the camera.
        raycaster: a scene already built for this scan (many views of it); without one
            the view is rasterised.
        key_light_deg: for a scan without colours, raise the light this far above the
            camera (towards the image's up): brow ridges, eye sockets and the nose then
            shade as in a portrait, where a light at the camera leaves a frontal face flat.
            Coloured scans keep the light at the camera.
    """
    hits, rays = frame_hits(scan.vertices, scan.faces, camera, raycaster)
    hit = hits.hit
    corners = scan.faces[hits.face[hit]]
    bary = hits.bary[hit].astype(np.float64)
    if scan.vertex_colors is not None:
        albedo = np.einsum("nk,nkc->nc", bary, scan.vertex_colors[corners].astype(np.float64))
    elif scan.uv is not None and scan.texture is not None:
        albedo = sample_texture_bilinear(scan.texture, np.einsum("nk,nkc->nc", bary, scan.uv[corners])).astype(np.float64)
    else:
        albedo = np.broadcast_to(UNCOLOURED_ALBEDO, (int(hit.sum()), 3))

    view = rays[hit] / np.linalg.norm(rays[hit], axis=1, keepdims=True)
    facing = (hits.normal[hit] * view).sum(axis=1)
    lambert = np.abs(facing)  # light at the camera
    if key_light_deg and scan.vertex_colors is None and scan.texture is None:
        towards_camera = hits.normal[hit] * -np.sign(facing)[:, None]
        to_light = -view + np.tan(np.radians(key_light_deg)) * -camera.rotation[1]  # row 1: the image's down
        to_light /= np.linalg.norm(to_light, axis=1, keepdims=True)
        lambert = np.clip((towards_camera * to_light).sum(axis=1), 0.0, 1.0)
    light = (1.0 - shading) + shading * (0.3 + 0.7 * lambert)

    rgb = np.tile(BACKGROUND, (camera.height * camera.width, 1))
    rgb[hit] = np.clip(np.rint(albedo * light[:, None]), 0, 255).astype(np.uint8)
    depth = np.where(hit, hits.t, 0.0).astype(np.float32)
    return Render(rgb.reshape(camera.height, camera.width, 3), depth.reshape(camera.height, camera.width))


class RenderParams(Section):
    width: int = Field(640, ge=64, le=8192, description="Image width, px.")
    height: int = Field(640, ge=64, le=8192, description="Image height, px.")
    fov_deg: float = Field(25.0, gt=1.0, lt=120.0, description="Vertical field of view of the frontal camera.")
    margin: float = Field(
        1.15, ge=1.0, le=4.0, description="The head's bounding sphere fills the view up to this margin."
    )
    shading: float = Field(
        0.5, ge=0.0, le=1.0, description="Lambert shading mixed into vertex/texture colours (0: flat colour, 1: full)."
    )
    key_light_deg: float = Field(
        30.0, ge=0.0, le=80.0,
        description="For scans without colours (and the colourless retries): the light this far above the camera, "
        "so the face's relief shades (0: at the camera).",
    )
