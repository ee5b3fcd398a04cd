"""``tools.inspect_scan --html``'s page on a small made-up scan: every layer is there in the scan's
own frame, and headless chromium draws it from file:// with no request beyond the page."""

from __future__ import annotations

import numpy as np
import trimesh
from conftest import drawn_pixels, open_page

from nphm_core.geometry.similarity import Similarity
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.registration.scan_viewer import scan_panels, write_scan_viewer
from nphm_core.scans.scan_io import Scan, save_scan

SCAN = ScanId("000", "neutral_open")
MM_PER_UNIT = 250.0


def made_up_scan(root) -> Layout:
    """A 100 mm sphere scanned in mm, its canonical frame 1/250 of it, landmarks on its front,
    a FLAME fit on it and a registration 1 mm outside it."""
    layout = Layout(root)
    sphere = trimesh.creation.icosphere(subdivisions=4)
    unit, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    colours = (np.clip(unit * 0.5 + 0.5, 0, 1) * 255).astype(np.uint8)
    save_scan(layout.scan_mesh(SCAN), Scan(vertices=unit * 100.0, faces=faces, vertex_colors=colours))
    write_json(layout.canonical_transform(SCAN), Similarity(1.0 / MM_PER_UNIT, np.eye(3), np.zeros(3)).to_json())
    front = unit[unit[:, 2] > 0.5][:68] * 100.0
    points = [None if i == 0 else p.tolist() for i, p in enumerate(front)]
    write_json(layout.landmarks_3d(SCAN), {"points": points, "template_points": points, "units": "mm"})
    save_scan(layout.flame_mesh(SCAN), Scan(vertices=unit * 100.0 / MM_PER_UNIT, faces=faces))
    save_scan(layout.registration(SCAN), Scan(vertices=unit * 101.0 / MM_PER_UNIT, faces=faces))
    return layout


def test_the_page_holds_the_scan_its_landmarks_and_fits_in_the_scans_frame(tmp_path):
    layout = made_up_scan(tmp_path)
    (panel,), bar = scan_panels(layout, SCAN)
    layers = {layer.name: layer for layer in panel.layers}
    assert list(layers) == [
        "scan", "landmarks detected", "landmarks on the template's convention", "FLAME fit", "registration (distance to scan)",
    ]  # fmt: skip
    assert len(layers["landmarks detected"].vertices) == 67  # the dropped one left out
    np.testing.assert_allclose(np.linalg.norm(layers["FLAME fit"].vertices, axis=1), 100.0, atol=1e-6)  # back in mm
    registration = layers["registration (distance to scan)"]
    np.testing.assert_allclose(np.linalg.norm(registration.vertices, axis=1), 101.0, atol=1e-6)
    # 1 mm off the scan (a little more over the sphere's flat facets): low on the 0-5 mm bar.
    assert bar.high == 5.0 and bar.unit == "mm"
    assert registration.colors[:, 2].mean() > 2 * registration.colors[:, 0].mean()  # blue, not red


def test_chromium_draws_the_page_with_no_request(browser, tmp_path):
    layout = made_up_scan(tmp_path)
    path = write_scan_viewer(layout, SCAN)
    assert path == layout.scan_viewer(SCAN) and path.stat().st_size < 10e6
    page, requests = open_page(browser, path)
    shown = drawn_pixels(page.screenshot())
    assert shown > 20000  # the sphere, ~250 px across
    assert page.locator(".colour-bar").is_visible()
    page.click("input[data-layer='scan']")
    page.click("input[data-layer='registration (distance to scan)']")
    assert drawn_pixels(page.screenshot()) > 20000  # the registration in its place
    assert requests == [path.as_uri()], requests
