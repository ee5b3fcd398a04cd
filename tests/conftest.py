"""Shared fixtures: small meshes made here, the shared ICT data located without copying it."""

from __future__ import annotations

import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
import trimesh

from nphm_core.sources.config import DataParams

PROJECT_ROOT = Path(__file__).resolve().parents[1]
ICT_NPZ = (PROJECT_ROOT / DataParams().ict_path).resolve()
"""The compact ICT-FaceKit file the pipeline reads by default (``data.ict_path``)."""
ICT_DIR = ICT_NPZ.parent


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Run the tests marked ``longest`` (end-to-end runs, minutes each) first, each beside
    one other test: under ``make test``'s ``-n 2 --maxschedchunk 1`` xdist hands every
    worker its first two tests in this order, so the longest start at once on different
    workers and the rest fill in around them, instead of one waiting for the other at the end."""
    slow = [item for item in items if item.get_closest_marker("longest")]
    quick = [item for item in items if not item.get_closest_marker("longest")]
    ordered = []
    for index, item in enumerate(slow):
        ordered += [item, *quick[index : index + 1]]
    items[:] = ordered + quick[len(slow) :]


@pytest.fixture(scope="session")
def synthetic_head():
    """The synthetic head model of seed 0 (``build_synthetic_head_model``), built once per
    test process: a build takes ~10 s, and a dozen modules read it (none may change it)."""
    import dataclasses

    from nphm_core.sources.synthetic_head import build_synthetic_head_model

    model = build_synthetic_head_model(seed=0)
    for field in dataclasses.fields(model):
        value = getattr(model, field.name)
        if isinstance(value, np.ndarray):
            value.flags.writeable = False  # a test that writes into the shared model fails
    return model


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def sphere() -> trimesh.Trimesh:
    """Unit icosphere, ~2.5k faces."""
    return trimesh.creation.icosphere(subdivisions=4, radius=1.0)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BROWSER_ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader"]
VIEWER_BUNDLE = PROJECT_ROOT / "viewer" / "dist" / "viewer.js"


@pytest.fixture(scope="module")
def browser():
    """Debian's chromium driven by Playwright (its own executable: no browser download),
    software WebGL; skips with the reason where chromium, the viewer or Playwright is missing."""
    if CHROMIUM is None:
        pytest.skip("no chromium on this machine (make test installs Debian's chromium where it can)")
    if not VIEWER_BUNDLE.is_file():
        pytest.skip(f"{VIEWER_BUNDLE}: the viewer is not built (make setup builds it with npm)")
    playwright = pytest.importorskip(
        "playwright.sync_api", reason="playwright is not installed (requirements/base.txt)"
    )
    with playwright.sync_playwright() as driver:
        launched = driver.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
        yield launched
        launched.close()


def open_page(browser, path, hash_: str = ""):
    page = browser.new_page(viewport={"width": 800, "height": 500})
    requests = []
    page.on("request", lambda request: requests.append(request.url))
    page.goto(path.as_uri() + hash_)
    page.wait_for_function("document.body.dataset.ready !== undefined", timeout=60000)
    return page, requests


def drawn_pixels(png: bytes) -> int:
    import cv2

    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    canvas = image[120:, :]  # below the toolbar and the panel titles
    return int((np.abs(canvas.astype(int) - 255).sum(axis=2) > 30).sum())


def requires_ict():
    return pytest.mark.skipif(
        not ICT_NPZ.exists(),
        reason=f"ICT-FaceKit Light not found at {ICT_DIR} (shared data is not in this checkout)",
    )


def git(root: Path, *args: str) -> str:
    """Run git in ``root`` with a throwaway identity; its stdout, stripped."""
    return subprocess.run(
        ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
        cwd=root,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()


def repo_with_experiment(
    repo: Path, name: str, baseline: dict[str, str | bytes], experiment: dict[str, str | bytes]
) -> tuple[str, str]:
    """A git repo at ``repo`` whose HEAD holds the ``baseline`` files and whose DVC
    experiment ``name`` (on ``refs/exps/``, as ``dvc exp save`` commits it) changes them to
    ``experiment``; returns the (baseline, experiment) commits."""
    repo.mkdir(parents=True, exist_ok=True)
    git(repo, "init", "-q")
    for files in (baseline, experiment):
        for path, content in files.items():
            (repo / path).parent.mkdir(parents=True, exist_ok=True)
            (repo / path).write_bytes(content if isinstance(content, bytes) else content.encode())
        git(repo, "add", "-A")
        git(repo, "commit", "-qm", "files")
    commit = git(repo, "rev-parse", "HEAD")
    first = git(repo, "rev-parse", "HEAD^")
    git(repo, "update-ref", f"refs/exps/{first[:2]}/{first[2:]}/{name}", commit)
    git(repo, "reset", "-q", "--hard", first)
    return first, commit


def returns_within(seconds: float, call, *errors: type[BaseException]):
    """``call()``'s result, or the exception of one of the ``errors`` types it raised; the
    test fails, rather than hangs, when it has not returned within ``seconds`` (the call
    runs on a daemon thread, left behind if it blocks)."""
    outcome: list = []

    def run() -> None:
        try:
            outcome.append(call())
        except errors as error:
            outcome.append(error)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(seconds)
    assert not worker.is_alive(), f"did not return within {seconds} s"
    return outcome[0]
