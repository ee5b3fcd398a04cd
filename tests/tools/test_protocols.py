"""The protocol files and the tool that runs them as DVC experiments."""
from __future__ import annotations

import pytest
from conftest import PROJECT_ROOT

from nphm_core.pipeline.errors import ParamsError
from nphm_core.pipeline.params import load_params_file
from tools.experiments import experiment_command, read_protocol

PARAMS = load_params_file(PROJECT_ROOT / "params.yaml")


def _settings(command: list[str]) -> dict[str, str]:
    flags = [command[i + 1] for i, word in enumerate(command) if word == "-S"]
    return dict(flag.split("=", 1) for flag in flags)


@pytest.mark.parametrize("name", ["ict-protocol", "ablations"])
def test_each_committed_protocol_names_only_keys_params_yaml_has(name):
    protocol = read_protocol(PROJECT_ROOT / "experiments" / f"{name}.yaml", PARAMS)
    assert protocol and all(protocol.values())


def test_the_ict_protocol_reads_the_kit_by_an_absolute_path(tmp_path):
    protocol = read_protocol(PROJECT_ROOT / "experiments" / "ict-protocol.yaml", PARAMS)
    command = experiment_command("dvc", "ict-protocol", protocol["ict-protocol"], tmp_path, PARAMS)
    assert command[:6] == ["dvc", "exp", "run", "--temp", "-n", "ict-protocol"]
    settings = _settings(command)
    assert settings["data.ict_path"] == str((tmp_path / PARAMS["data"]["ict_path"]).resolve())
    assert settings["data.expressions"] == "[neutral_open, smile, brow_raise, mouth_open, jaw_left]"
    assert settings["train_identity.optimiser.steps"] == "2000"


def test_an_experiment_on_another_source_leaves_the_kit_path_alone(tmp_path):
    """Setting data.ict_path where no stage reads it would change acquire's params and rerun
    every stage of an ablation for nothing."""
    command = experiment_command("dvc", "k12", {"nphm.identity.anchors": 12, "nphm.identity.symmetric": False}, tmp_path, PARAMS)
    assert _settings(command) == {"nphm.identity.anchors": "12", "nphm.identity.symmetric": "false"}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("k12:\n  nphm.identity.anchor: 12\n", "experiment 'k12' sets 'nphm.identity.anchor', which params.yaml does not have"),
        ("- nphm.identity.anchors\n", "a protocol maps each experiment name to its params"),
        ("k12: [\n", "cannot read protocol"),
    ],
)
def test_a_bad_protocol_is_refused_in_one_line_naming_the_file(tmp_path, text, message):
    path = tmp_path / "protocol.yaml"
    path.write_text(text)
    with pytest.raises(ParamsError, match=message) as raised:
        read_protocol(path, PARAMS)
    assert str(path) in str(raised.value) and "\n" not in str(raised.value)
