"""The package layers of ``nphm_core``: a lower package never imports a higher one."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
from conftest import PROJECT_ROOT

from nphm_core import LAYERS

PACKAGE = "nphm_core"
_DYNAMIC_IMPORTS = {"import_module", "__import__", "find_spec"}


def module_name(path: Path, package_root: Path) -> str:
    """``<package_root>/geometry/ops.py`` -> ``nphm_core.geometry.ops`` (``__init__`` drops)."""
    parts = (package_root.name, *path.relative_to(package_root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, package_root: Path) -> set[str]:
    """Every ``nphm_core`` module ``path`` imports, at the top or inside a function, in any
    form: ``import nphm_core.x``, ``from nphm_core.x import y``, ``from nphm_core import x``,
    relative ``from ..x import y`` (resolved against the file's own package) and
    ``importlib.import_module`` / ``__import__`` / ``find_spec`` of a literal name."""
    module = module_name(path, package_root)
    own_package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = own_package.split(".")[: len(own_package.split(".")) - (node.level - 1)] if node.level else []
            source = ".".join([*base, *([node.module] if node.module else [])])
            found.add(source)
            # `from nphm_core import models` or `from .. import models` names a package
            found.update(f"{source}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Call) and _called_name(node.func) in _DYNAMIC_IMPORTS and node.args:
            if isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                found.add(node.args[0].value)
    return {name for name in found if name.split(".")[0] == PACKAGE and name.count(".") >= 1}


def _called_name(func: ast.expr) -> str:
    return func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""


def layer(module: str) -> int | None:
    """The layer index of ``nphm_core.<package>...``; None for a name that is no layer
    (an attribute of the package itself, such as ``nphm_core.LAYERS``)."""
    package = module.split(".")[1]
    return LAYERS.index(package) if package in LAYERS else None


def upward_imports(package_root: Path) -> list[str]:
    """``"<module> -> <imported>"`` for every import of a higher layer under ``package_root``."""
    violations = []
    for path in sorted(package_root.rglob("*.py")):
        module = module_name(path, package_root)
        if module.count(".") < 1 or layer(module) is None:
            continue
        for imported in sorted(imported_modules(path, package_root)):
            target = layer(imported)
            if target is not None and target > layer(module):
                violations.append(f"{module} -> {imported}")
    return violations


def test_every_module_sits_in_a_layer():
    package = PROJECT_ROOT / PACKAGE
    loose = [p.name for p in package.glob("*.py") if p.name != "__init__.py"]
    assert not loose, f"modules outside the layer packages: {loose}"
    assert sorted(p.name for p in package.iterdir() if p.is_dir() and p.name != "__pycache__") == sorted(LAYERS)


def test_no_package_imports_a_higher_one():
    violations = upward_imports(PROJECT_ROOT / PACKAGE)
    assert not violations, "lower layer imports a higher one:\n" + "\n".join(violations)


@pytest.mark.parametrize(
    "planted",
    [
        "from ..models import x",
        "from ..models.anchors import AnchorLayout",
        "from .. import models",
        "from nphm_core import models",
        "from nphm_core.models import x",
        "import nphm_core.models.anchors",
        "import importlib\nimportlib.import_module('nphm_core.models')",
        "def f():\n    return __import__('nphm_core.evaluation')",
    ],
)
def test_the_check_finds_a_planted_upward_import(tmp_path, planted):
    root = tmp_path / PACKAGE
    for package in LAYERS:
        (root / package).mkdir(parents=True)
        (root / package / "__init__.py").write_text("")
    (root / "__init__.py").write_text("")
    (root / "geometry" / "ops.py").write_text("from . import units\nimport numpy\n")
    (root / "models" / "fit.py").write_text("from ..geometry import ops\nfrom nphm_core import pipeline\n")
    assert upward_imports(root) == [], "downward and sideways imports are allowed"
    (root / "geometry" / "planted.py").write_text(planted + "\n")
    found = upward_imports(root)
    assert len(found) >= 1 and all(v.startswith("nphm_core.geometry.planted -> nphm_core.") for v in found), found


def test_the_layer_list_is_the_one_readme_and_docstring_show():
    import nphm_core

    shown = re.findall(r"``(\w+)``", nphm_core.__doc__.split("\n\n")[1].split(".")[0])
    assert tuple(shown) == LAYERS, shown
    readme = (PROJECT_ROOT / "README.md").read_text()
    tree = re.findall(r"^  (\w+)/ ", readme.split("## The code", 1)[1], flags=re.MULTILINE)
    assert tuple(reversed(tree)) == LAYERS, tree


def test_tests_mirror_the_packages():
    tests = PROJECT_ROOT / "tests"
    for package in LAYERS:
        assert list((tests / package).glob("test_*.py")), f"tests/{package}/ has no tests"


def test_no_module_of_a_script_folder_shadows_the_standard_library():
    """``python tools/code_deps.py`` puts ``tools/`` first on ``sys.path``: a
    ``tools/inspect.py`` would then stand in for the standard library's ``inspect``
    everywhere in that process."""
    import sys

    for folder in ("tools", "stages", "bench"):
        clashes = [p.name for p in (PROJECT_ROOT / folder).glob("*.py") if p.stem in sys.stdlib_module_names]
        assert not clashes, f"{folder}/: {clashes} shadow standard library modules"
