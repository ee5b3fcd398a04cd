"""The model folder that ships in the repo (``models/nphm/``) loads and meshes as the
README's first model example says, with nothing trained first."""

from __future__ import annotations

import json

from conftest import PROJECT_ROOT

from nphm_core.api import HeadModel
from nphm_core.api.model_card import model_card
from nphm_core.scans.scan_io import load_scan

SHIPPED = PROJECT_ROOT / "models" / "nphm"


def test_the_readme_example_runs_on_the_shipped_model(tmp_path, monkeypatch):
    readme = (PROJECT_ROOT / "README.md").read_text()
    example = readme.split("## A trained model, without training", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    (tmp_path / "models").symlink_to(PROJECT_ROOT / "models")
    monkeypatch.chdir(tmp_path)
    exec(compile(example, "README.md", "exec"), {})
    head = load_scan(tmp_path / "out" / "head.ply")
    # a head, not a blob or an empty lattice: ~0.2 units (50 mm) and more across, closed
    extent = head.vertices.max(axis=0) - head.vertices.min(axis=0)
    assert head.vertices.shape[0] > 5000 and (extent > 0.2).all() and (extent < 1.6).all()


def test_the_shipped_model_card_names_its_data_code_and_evaluation():
    card = json.loads((SHIPPED / "model.json").read_text())["card"]
    assert card["model"] == "nphm" and len(card["code_version"]) == 40
    assert card["params"] and card["data"] and card["evaluation"]["identity"]["nphm"]
    model = HeadModel.load(SHIPPED)
    assert len(model.subjects) == model.identity_codes.shape[0] >= 2 and model.expression is not None
    assert (SHIPPED / "README.md").read_text().startswith("# Head model `nphm`")


def test_the_shipped_model_card_is_the_one_its_model_json_gives():
    """The Markdown card is written from ``model.json``; after a change to how cards read,
    the shipped one is written again, not left saying what the code no longer says."""
    description = json.loads((SHIPPED / "model.json").read_text())
    assert (SHIPPED / "README.md").read_text() == model_card(description, "nphm", "models/nphm")
