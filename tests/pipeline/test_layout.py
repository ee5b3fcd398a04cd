from pathlib import Path

import pytest

from nphm_core.pipeline.layout import Layout, ScanId


def test_scan_id_round_trips():
    scan = ScanId("017", "neutral_open")
    assert ScanId.parse(str(scan)) == scan
    assert str(scan) == "017/neutral_open"


@pytest.mark.parametrize("bad", ["a/b/c", "only", "../x/y", "x/.."])
def test_scan_id_rejects_bad_text(bad):
    with pytest.raises(ValueError):
        ScanId.parse(bad)


def test_layout_paths_follow_the_documented_scheme(tmp_path: Path):
    layout = Layout(tmp_path)
    scan = ScanId("003", "smile")
    assert layout.scan_mesh(scan) == tmp_path / "data/acquire/003/smile/scan.ply"
    assert layout.render_rgb(scan).parent == tmp_path / "data/render/003/smile"
    assert layout.metrics("render") == tmp_path / "metrics/render.json"
    assert layout.preview("landmarks", scan) == tmp_path / "previews/landmarks/003_smile.png"
    assert layout.ground_truth(scan).is_relative_to(tmp_path / "data/ground_truth")
    assert not layout.ground_truth(scan).is_relative_to(layout.stage_dir("acquire"))
