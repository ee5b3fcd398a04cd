"""The offline 3D pages: what a page holds (decimated, quantised, deterministic), and in a
real browser (Debian's chromium driven by Playwright, from file://) that the meshes are
drawn, a layer toggles, the colour bar shows and no request leaves the page."""

from __future__ import annotations

import base64
import gzip
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import drawn_pixels, open_page

from nphm_core.scans import viewer
from nphm_core.scans.viewer import ColourBar, Layer, Panel, ViewerError, page_html, write_viewer

needs_bundle = pytest.mark.skipif(
    not viewer.BUNDLE.is_file(), reason=f"{viewer.BUNDLE}: the viewer is not built (make setup builds it with npm)"
)


def scene_of(html: str) -> dict:
    return json.loads(re.search(r'<script id="nphm-scene" type="application/json">(.*?)</script>', html, re.S)[1])


def unpacked(text: str, dtype) -> np.ndarray:
    return np.frombuffer(gzip.decompress(base64.b64decode(text)), dtype=dtype)


def sphere(subdivisions: int = 3, offset=(0.0, 0.0, 0.0)) -> Layer:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    vertices = np.asarray(mesh.vertices) * 0.1 + offset
    colors = (np.clip(np.asarray(mesh.vertices) * 0.5 + 0.5, 0, 1) * 255).astype(np.uint8)
    return Layer("sphere", vertices, np.asarray(mesh.faces), colors)


@needs_bundle
def test_a_page_holds_its_layers_quantised_and_is_the_same_bytes_twice(tmp_path):
    layer = sphere()
    points = Layer("points", layer.vertices[:50] * 1.1, color="#ff0000")
    html = page_html("two", [Panel("a", [layer, points])])
    assert html == page_html("two", [Panel("a", [layer, points])])
    scene = scene_of(html)
    low, high = np.array(scene["box"]["min"]), np.array(scene["box"]["max"])
    encoded = scene["panels"][0]["layers"][0]
    decoded = low + unpacked(encoded["positions"], np.uint16).reshape(-1, 3) / 65535 * (high - low)
    assert np.abs(decoded - layer.vertices).max() <= (high - low).max() / 65535
    np.testing.assert_array_equal(unpacked(encoded["faces"], np.uint32).reshape(-1, 3), layer.faces)
    np.testing.assert_array_equal(unpacked(encoded["colors"], np.uint8).reshape(-1, 3), layer.colors)
    assert scene["panels"][0]["layers"][1]["kind"] == "points" and "faces" not in scene["panels"][0]["layers"][1]
    # A name that would close the scene's script element stays inside it.
    tricky = Layer("a</script><b>", layer.vertices, layer.faces)
    assert scene_of(page_html("t", [Panel("a", [tricky])]))["panels"][0]["layers"][0]["name"] == "a</script><b>"


@needs_bundle
def test_a_mesh_over_the_face_budget_is_decimated_with_its_colours():
    layer = sphere(subdivisions=5)  # 20,480 faces
    scene = scene_of(page_html("big", [Panel("a", [layer])], max_faces=5000))
    encoded = scene["panels"][0]["layers"][0]
    faces = unpacked(encoded["faces"], np.uint32).reshape(-1, 3)
    colours = unpacked(encoded["colors"], np.uint8).reshape(-1, 3)
    assert 4000 <= len(faces) <= 5000 and len(colours) == faces.max() + 1


def test_a_missing_bundle_or_bad_layers_are_one_line_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(viewer, "BUNDLE", tmp_path / "viewer.js")
    with pytest.raises(ViewerError, match="viewer.js: the 3D viewer is not built"):
        page_html("x", [Panel("a", [sphere()])])
    (tmp_path / "viewer.js").write_text("")
    with pytest.raises(ValueError, match="non-finite"):
        page_html("x", [Panel("a", [Layer("nan", np.full((3, 3), np.nan), np.array([[0, 1, 2]]))])])
    with pytest.raises(ValueError, match="at least one layer"):
        page_html("x", [Panel("a", [])])


def test_the_page_draws_toggles_shows_its_colour_bar_and_fetches_nothing(browser, tmp_path):
    bar = ColourBar("distance", 0.0, 5.0, "mm", np.array([[0, 0, 255], [255, 0, 0]]))
    fit = sphere(offset=(0.0, 0.0, 0.0))
    fit.name = "fit"
    path = write_viewer(
        tmp_path / "page.html", "test", [Panel("scan", [sphere()]), Panel("fit", [fit])], colour_bar=bar
    )
    page, requests = open_page(browser, path)
    first = page.screenshot()
    assert drawn_pixels(first) > 0.5 * 800 * 380  # two spheres filling their panels (measured: 76%)
    assert page.locator(".colour-bar").is_visible() and "5 mm" in page.locator(".colour-bar").inner_text()
    assert page.locator(".panel-title").all_inner_texts() == ["scan", "fit"]
    page.click("input[data-layer='sphere']")
    hidden = page.screenshot()
    assert 0.3 < drawn_pixels(hidden) / drawn_pixels(first) < 0.7  # one sphere left (measured: 0.51)
    assert requests == [path.as_uri()], requests
    page.close()


def test_a_layer_named_in_the_hash_opens_hidden(browser, tmp_path):
    path = write_viewer(tmp_path / "page.html", "test", [Panel("scan", [sphere()])])
    shown, _ = open_page(browser, path)
    hidden, _ = open_page(browser, path, "#hide=sphere")
    assert drawn_pixels(hidden.screenshot()) < 100 < drawn_pixels(shown.screenshot())
    assert not hidden.locator("input[data-layer='sphere']").is_checked()


PLOTS_TEMPLATE = viewer.BUNDLE.parent / "dvc_plots.html"


def test_dvc_plots_show_draws_its_curves_offline_with_the_projects_template(browser, tmp_path):
    """The project's .dvc/config names the template that inlines vega; a DVC project using
    it renders a titled curve with no request beyond the page itself."""
    if not PLOTS_TEMPLATE.is_file():
        pytest.skip(f"{PLOTS_TEMPLATE}: not built (make setup builds it with npm)")
    config = (viewer.BUNDLE.parents[2] / ".dvc" / "config").read_text()
    assert "html_template = ../viewer/dist/dvc_plots.html" in config
    dvc = [str(Path(sys.executable).parent / "dvc")]
    subprocess.run([*dvc, "init", "--no-scm", "-q"], cwd=tmp_path, check=True, timeout=120)
    (tmp_path / "loss.tsv").write_text("step\tloss\n1\t0.5\n2\t0.3\n3\t0.2\n")
    (tmp_path / "dvc.yaml").write_text('plots:\n  - loss.tsv:\n      x: step\n      y: loss\n      title: "toy: loss per step"\n')
    shown = subprocess.run(
        [*dvc, "plots", "show", "-o", "out", "--html-template", str(PLOTS_TEMPLATE)],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert "cdn.jsdelivr" not in (tmp_path / "out" / "index.html").read_text()
    page = browser.new_page()
    requests = []
    page.on("request", lambda request: requests.append(request.url))
    page.goto((tmp_path / "out" / "index.html").as_uri())
    page.wait_for_function("document.querySelectorAll('.vega-embed svg, .vega-embed canvas').length > 0", timeout=60000)
    assert requests == [(tmp_path / "out" / "index.html").as_uri()], requests
    page.close()
