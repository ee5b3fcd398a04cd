"""The pipeline's declarations agree with the code: params.yaml with the schema, key by
key; each stage's DVC code deps with what it imports; its DVC params with what changes
its result."""
from __future__ import annotations

import ast
import importlib

import pytest
import yaml
from conftest import PROJECT_ROOT

from nphm_core.core.params import SECTION_NAMES, BaseParams, Section, result_keys
from nphm_core.core.pipeline import code_deps, entry_module, import_closure, stage_entries
from nphm_core.models.config import (
    EXPRESSION_MODEL_SECTIONS,
    PAPER_EXPRESSION,
    PAPER_IDENTITY,
    ExpressionModelParams,
    IdentityModelParams,
)

DVC_YAML = PROJECT_ROOT / "dvc.yaml"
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
def test_code_deps_cover_exactly_what_the_stage_imports(stage):
    """Every project file the stage imports (at any depth, also inside functions; from its
    module and from a launcher such as ``stages._torchrun``) lies under a declared code dep, and every declared dep holds one of them (packages' empty
    ``__init__.py`` files, docstrings alone, aside)."""
    declared = [PROJECT_ROOT / dep for dep in code_deps(DVC_YAML, entry_module(ENTRIES[stage]))]
    words = ENTRIES[stage]["cmd"].split()
    launched = [module for flag, module in zip(words, words[1:]) if flag == "-m" and module.startswith("stages.")]
    imported = [
        path
        for path in {path for module in launched for path in import_closure(PROJECT_ROOT, module)}
        if not (path.name == "__init__.py" and not _runs_code(path))
    ]
    uncovered = [str(p.relative_to(PROJECT_ROOT)) for p in imported if not any(p.is_relative_to(d) for d in declared)]
    assert not uncovered, f"{stage} runs code its dvc.yaml deps do not list: {uncovered}"
    unused = [str(d.relative_to(PROJECT_ROOT)) for d in declared if not any(p.is_relative_to(d) for p in imported)]
    assert not unused, f"{stage} lists code deps it never imports: {unused}"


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


def _runs_code(path) -> bool:
    """Whether a module holds more than a docstring."""
    body = ast.parse(path.read_text()).body
    return any(not (isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)) for node in body)
