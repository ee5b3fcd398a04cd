"""The package layers of ``nphm_core``: a lower package never imports a higher one."""
from __future__ import annotations

import ast

from conftest import PROJECT_ROOT

LAYERS = ("geometry", "core", "sources", "frontend", "registration", "models", "evaluation", "api")
"""Bottom to top: pure geometry ops; the house (layout, params, runner, formats, previews);
scan sources; the front half (render, landmarks, back-projection, rigid alignment);
registration (FLAME-format fit, hair, ARAP); the models and their training; evaluation;
the public API that uses a trained model."""


def imported_modules(path) -> set[str]:
    """Every ``nphm_core`` module ``path`` imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {name for name in found if name.startswith("nphm_core.")}


def layer(module: str) -> int:
    return LAYERS.index(module.split(".")[1])


def test_every_module_sits_in_a_layer():
    package = PROJECT_ROOT / "nphm_core"
    loose = [p.name for p in package.glob("*.py") if p.name != "__init__.py"]
    assert not loose, f"modules outside the layer packages: {loose}"
    assert sorted(p.name for p in package.iterdir() if p.is_dir() and p.name != "__pycache__") == sorted(LAYERS)


def test_no_package_imports_a_higher_one():
    violations = []
    for path in sorted((PROJECT_ROOT / "nphm_core").rglob("*.py")):
        module = ".".join(path.relative_to(PROJECT_ROOT).with_suffix("").parts)
        if module.count(".") < 2:
            continue
        for imported in imported_modules(path):
            if layer(imported) > layer(module):
                violations.append(f"{module} -> {imported}")
    assert not violations, "lower layer imports a higher one:\n" + "\n".join(violations)


def test_tests_mirror_the_packages():
    tests = PROJECT_ROOT / "tests"
    for package in LAYERS:
        assert list((tests / package).glob("test_*.py")), f"tests/{package}/ has no tests"
