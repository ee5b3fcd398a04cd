import subprocess
import sys

import pytest
import yaml
from conftest import PROJECT_ROOT

from nphm_core.frontend.config import LandmarksParams
from nphm_core.pipeline.errors import ParamsError
from nphm_core.pipeline.params import BaseParams, describe_section, load_params_file, parse_section
from nphm_core.scans.render import RenderParams
from nphm_core.sources.config import DataParams


def test_project_params_validate():
    params = load_params_file(PROJECT_ROOT / "params.yaml")
    for name, model in [("base", BaseParams), ("data", DataParams), ("render", RenderParams), ("landmarks", LandmarksParams)]:
        parse_section(params, name, model)


@pytest.mark.parametrize(
    "section, model, raw, message",
    [
        ("render", RenderParams, {"widht": 10}, "params: render.widht: unknown key"),
        ("render", RenderParams, {"width": "wide"}, "params: render.width: Input should be a valid integer"),
        ("render", RenderParams, {"width": -4}, "params: render.width: Input should be greater than or equal to 64"),
        ("landmarks", LandmarksParams, {"detector": "facepp"}, "params: landmarks.detector: Input should be 'mediapipe' or 'dlib'"),
        ("data", DataParams, {"scanner": {"yaw_deg": 500}}, "params: data.scanner.yaw_deg: Input should be less than or equal to 90"),
        ("base", BaseParams, {"executor": {"workers": 0}}, "params: base.executor.workers:"),
    ],
)
def test_bad_params_name_the_key(section, model, raw, message):
    with pytest.raises(ParamsError) as error:
        parse_section({section: raw}, section, model)
    assert str(error.value).startswith(message)
    assert "\n" not in str(error.value)


def test_missing_section_takes_defaults():
    assert parse_section({}, "render", RenderParams) == RenderParams()


def test_unreadable_yaml_is_one_line(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("render: [unclosed\n")
    with pytest.raises(ParamsError) as error:
        load_params_file(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


def test_help_text_lists_every_key():
    text = describe_section("data", DataParams)
    for key in DataParams.model_fields:
        assert key in text
    assert "yaw_deg" in text and "Random head yaw" in text


def test_params_file_keys_match_the_models():
    """params.yaml spells out every key, so users see what they can change."""
    params = yaml.safe_load((PROJECT_ROOT / "params.yaml").read_text())
    assert set(params["render"]) == set(RenderParams.model_fields)
    assert set(params["data"]) == set(DataParams.model_fields)
    assert set(params["data"]["scanner"]) == set(DataParams.model_fields["scanner"].default_factory().model_fields)


def test_an_unknown_section_names_itself_and_the_nearest_one(tmp_path):
    """A typo in a section's name would otherwise run on that section's defaults."""
    params = yaml.safe_load((PROJECT_ROOT / "params.yaml").read_text())
    params["splt"] = params.pop("split")
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    with pytest.raises(ParamsError, match=r"params.yaml: unknown section 'splt'; did you mean 'split'\?"):
        load_params_file(path)
    for stage in ("acquire", "evaluate"):
        result = subprocess.run(
            [sys.executable, "-m", f"stages.{stage}", "--params", str(path), "--root", str(tmp_path)],
            cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        lines = [line for line in result.stderr.splitlines() if line.startswith(f"{stage}:")]
        assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
        assert len(lines) == 1 and "unknown section 'splt'" in lines[0]
