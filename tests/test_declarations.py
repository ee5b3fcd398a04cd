"""The pipeline's declarations agree with the code: params.yaml with the schema, key by
key; each stage's DVC code deps with what it imports; its DVC params with what changes
its result."""
from __future__ import annotations

import importlib
import importlib.util

import pytest
import yaml
from conftest import PROJECT_ROOT

from nphm_core.models.config import (
    EXPRESSION_MODEL_SECTIONS,
    PAPER_EXPRESSION,
    PAPER_IDENTITY,
    ExpressionModelParams,
    IdentityModelParams,
)
from nphm_core.pipeline.params import SECTION_NAMES, BaseParams, Section, result_keys
from nphm_core.pipeline.stage_code import code_deps, entry_module, stage_code_files, stage_entries

DVC_YAML = PROJECT_ROOT / "dvc.yaml"
_spec = importlib.util.spec_from_file_location("code_deps_tool", PROJECT_ROOT / "tools" / "code_deps.py")
code_deps_tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(code_deps_tool)
ENTRIES = stage_entries(DVC_YAML)


def stage_sections(entry: dict) -> dict[str, type[Section]]:
    """The params sections a DVC stage's command validates, by their params.yaml names."""
    sections = {"base": BaseParams, **importlib.import_module(entry_module(entry)).SECTIONS}
    words = entry["cmd"].split()
    if "--model" in words:
        model = words[words.index("--model") + 1]
        sections[model] = EXPRESSION_MODEL_SECTIONS[model]
    return sections


def leaves(data: dict, prefix: str = "") -> dict[str, object]:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(leaves(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def schema() -> dict[str, type[Section]]:
    every: dict[str, type[Section]] = {}
    for entry in ENTRIES.values():
        every.update(stage_sections(entry))
    return every


def test_params_yaml_is_the_schema_key_by_key():
    """Every key, and every default, of params.yaml is the schema's: ``--help`` shows what runs."""
    given = yaml.safe_load((PROJECT_ROOT / "params.yaml").read_text())
    sections = schema()
    assert sorted(given) == sorted(sections) == sorted(SECTION_NAMES)
    for name, model in sections.items():
        expected = leaves(model().model_dump(mode="json"), f"{name}.")
        actual = leaves(given[name], f"{name}.")
        assert sorted(actual) == sorted(expected), name
        differ = {key: (actual[key], expected[key]) for key in expected if actual[key] != expected[key]}
        assert not differ, f"params.yaml vs schema default: {differ}"


def test_the_paper_sizes_are_one_valid_config_each():
    identity = IdentityModelParams(**PAPER_IDENTITY)
    expression = ExpressionModelParams(**PAPER_EXPRESSION)
    assert (identity.global_dim, identity.local_dim, identity.hidden) == (64, 32, 200)
    assert (expression.expression_dim, expression.hidden, expression.layers) == (200, 512, 6)
    for model, paper in ((IdentityModelParams, PAPER_IDENTITY), (ExpressionModelParams, PAPER_EXPRESSION)):
        for key, value in paper.items():
            assert f"paper: {value}" in model.model_fields[key].description or getattr(model(), key) == value, key


@pytest.mark.parametrize("stage", sorted(ENTRIES))
def test_code_deps_are_exactly_the_files_the_stage_imports(stage):
    """The stage's code deps are the project files its command imports at any depth (from
    its module and from a launcher such as ``stages._torchrun``, also inside functions), one
    by one: a change to a module reruns the stages that run it and no other."""
    declared = code_deps(DVC_YAML, entry_module(ENTRIES[stage]))
    imported = stage_code_files(PROJECT_ROOT, ENTRIES[stage])
    assert sorted(declared) == sorted(imported), (
        f"{stage}: dvc.yaml lists {sorted(set(declared) - set(imported))} it does not import and misses "
        f"{sorted(set(imported) - set(declared))}; run python tools/code_deps.py"
    )
    assert all((PROJECT_ROOT / path).is_file() for path in declared), f"{stage}: a code dep is a folder"


def test_the_code_deps_writer_replaces_code_entries_only():
    text = (
        "stages:\n  a:\n    cmd: x\n    deps: &shared\n      - stages/a.py\n      - nphm_core/pipeline\n"
        "      - data/in\n    outs:\n      - data/a\n  b:\n    cmd: y\n    deps: *shared\n"
    )
    wanted = {"a": ["stages/a.py", "nphm_core/pipeline/x.py"], "b": ["stages/a.py", "nphm_core/pipeline/x.py"]}
    written, changed = code_deps_tool.rewritten(text, wanted)
    assert changed == ["a"]
    assert "      - stages/a.py\n      - nphm_core/pipeline/x.py\n      - data/in\n    outs:\n      - data/a\n" in written
    assert code_deps_tool.rewritten(written, wanted) == (written, [])
    with pytest.raises(ValueError, match="b shares a's deps"):
        code_deps_tool.rewritten(text, {**wanted, "b": ["stages/b.py"]})


@pytest.mark.parametrize("stage", sorted(ENTRIES))
def test_dvc_params_are_the_keys_that_change_the_result(stage):
    """Every listed key is in params.yaml and covers only result keys (no executor or
    logging key: they rerun nothing); every section the stage reads is listed."""
    listed = ENTRIES[stage].get("params", [])
    sections = stage_sections(ENTRIES[stage])
    schema_leaves = [leaf for name, model in sections.items() for leaf in leaves(model().model_dump(mode="json"), f"{name}.")]
    results = [key for name, model in sections.items() for key in result_keys(name, model)]

    def under(key: str, prefixes: list[str]) -> bool:
        return any(key == prefix or key.startswith(f"{prefix}.") for prefix in prefixes)

    for key in listed:
        covered = [leaf for leaf in schema_leaves if under(leaf, [key])]
        assert covered, f"{stage}: {key} is no key of the sections it reads"
        assert all(under(leaf, results) for leaf in covered), f"{stage}: {key} holds a key that changes no result"
    for name in sections:
        if name != "base":
            assert any(under(key, [name]) for key in listed), f"{stage} reads {name}: not in dvc.yaml"




def test_dvc_metrics_are_the_headline_files_evaluate_writes():
    """Only the headline rows are DVC metrics (``dvc metrics show`` fits a terminal); each
    stage's own figures are plain outputs, all of them declared."""
    from nphm_core.evaluation.config import METHODS
    from nphm_core.pipeline.layout import Layout

    layout = Layout(PROJECT_ROOT)
    declared = {name: [next(iter(m)) if isinstance(m, dict) else m for m in entry.get("metrics", [])] for name, entry in stage_entries(DVC_YAML).items()}
    assert {name: files for name, files in declared.items() if files} == {
        "evaluate": [layout.headline_metrics(m).relative_to(PROJECT_ROOT).as_posix() for m in METHODS]
    }
    for name, entry in stage_entries(DVC_YAML).items():
        outs = [next(iter(o)) if isinstance(o, dict) else o for o in entry.get("outs", [])]
        if name != "scan_manifest":
            assert layout.metrics(name).relative_to(PROJECT_ROOT).as_posix() in outs, name
