"""A model folder's Markdown card says what ``model.json`` says: data, networks, code and
the evaluation, with its intervals, or that a part is missing."""

from __future__ import annotations

import copy

from nphm_core.api.model_card import model_card

DESCRIPTION = {
    "format": "nphm-head-model/1",
    "frame": "canonical NPHM",
    "identity": {
        "network": {"anchors": 39, "symmetric": True, "layers": 4, "hidden": 200, "global_dim": 64, "local_dim": 32},
        "subjects": [f"{i:03d}" for i in range(34)],
    },
    "expression": {"network": {"layers": 4, "hidden": 256, "expression_dim": 32}, "scans": ["000/smile"] * 170},
    "card": {
        "model": "nphm",
        "code_version": "5295554abc",
        "created": "2026-12-21T08:00:00+00:00",
        "data": {"source": "ict", "has_truth": True},
        "identity_training": {"steps": 2000, "processes": 2, "final_loss": {"total": 0.0123}},
        "evaluation": {
            "identity": {"nphm": {"chamfer_l1_mm": 0.91234, "chamfer_l1_mm_ci95": [0.8, 1.01], "fscore_1.5mm": 0.88}},
            "head": {"identity": {"nphm": {"chamfer_l1_mm": 2.5}}},
        },
    },
}


def test_the_card_gives_the_data_networks_code_and_each_evaluated_figure():
    card = model_card(DESCRIPTION, "nphm-ict")
    assert 'HeadModel.load("nphm-ict")' in card
    assert "source: ict" in card and "34 training people" in card and "170 training scans" in card
    assert "members 4 x 200; codes 64 global + 40 x 32 local (one per anchor, one for the global member)" in card and "4 x 256, code 32" in card
    assert "commit 5295554abc" in card and "2000 steps on 2 process(es), final loss 0.0123" in card
    assert "| NPHM | 0.912 | 0.800-1.010 | 0.880 | 2.500 |" in card
    assert "**expression**" not in card, "a task the evaluation lacks gets no table"


def test_a_card_without_evaluation_or_expression_says_so():
    description = copy.deepcopy(DESCRIPTION)
    del description["expression"]
    del description["card"]["evaluation"]
    card = model_card(description, "m")
    assert "expression: none (identity only)" in card and "Not evaluated" in card and "0 training scans" in card


def test_the_card_counts_the_held_out_people_and_loads_from_where_it_was_saved():
    description = copy.deepcopy(DESCRIPTION)
    description["card"]["params"] = "split:\n  held_out: 6\n"
    card = model_card(description, "nphm", "models/nphm")
    assert card.startswith("# Head model `nphm`") and 'HeadModel.load("models/nphm")' in card
    assert "## Evaluation (6 held-out people," in card
    assert "## Evaluation (held-out people," in model_card(DESCRIPTION, "nphm")  # no params: no count


def test_a_synthetic_model_warns_about_real_scans():
    description = copy.deepcopy(DESCRIPTION)
    description["card"]["data"]["source"] = "synthetic"
    assert "not scans of real people" in model_card(description, "m")
    assert "not scans of real people" not in model_card(DESCRIPTION, "m")
