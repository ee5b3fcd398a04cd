"""``bench.identity_spread``'s held-out runs: the bars checked at 2 sd on ICT, the tuning
seeds refused."""
from __future__ import annotations

import sys

import pytest

from bench import identity_spread


def test_the_bars_are_checked_on_icts_median_at_twice_the_spread():
    within = {name: bar - 0.1 for name, bar in identity_spread.BARS.items()}
    summary = {"ict": {"2": {**within, "arap_correspondence_mm": identity_spread.BARS["arap_correspondence_mm"] + 0.1}}}
    met = identity_spread.bars_met(summary)
    assert set(met) == set(identity_spread.BARS) and [name for name, ok in met.items() if not ok] == ["arap_correspondence_mm"]
    assert identity_spread.bars_met({"ict": {"2": {**within, "canonical_rotation_deg": None}}})["canonical_rotation_deg"] is False
    assert identity_spread.bars_met({"synthetic": {"2": within}, "ict": {"1": within}}) == {}


def test_a_held_out_run_refuses_a_tuning_seed(monkeypatch, capsys, tmp_path):
    argv = ["identity_spread", "--role", "held_out", "--seeds", "1", "2", "--out", str(tmp_path / "out.json")]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as stopped:
        identity_spread.main()
    assert stopped.value.code == 2
    assert "--role held_out: seeds [1] are tuning seeds [0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "out.json").exists()
