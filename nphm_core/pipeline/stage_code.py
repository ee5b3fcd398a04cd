"""What each stage runs, from its one declaration: the code deps of its entry in ``dvc.yaml``.

A stage's DVC code deps (``stages/<stage>.py``, the helpers it imports, the ``nphm_core``
modules it runs, file by file: ``tools/code_deps.py`` writes them from
:func:`stage_code_files`) are the single list of the code its result depends on:
DVC reruns the stage when one of them changes, and the stage's per-item fingerprint
hashes the same files, so an item is recomputed exactly when that code changed.
:func:`import_closure` finds what a module really imports, for the test that keeps the
declarations complete.
"""
from __future__ import annotations

import ast
import hashlib
from pathlib import Path

import yaml

CODE_ROOTS = ("stages/", "nphm_core", "viewer/")
"""Where a stage's code deps live: Python modules, and the files they declare in
``CODE_ASSETS`` (the 3D viewer's JavaScript sources, inlined into the pages a stage writes)."""


def stage_entries(dvc_yaml: Path) -> dict[str, dict]:
    """``dvc.yaml``'s stages: name -> entry (``cmd``, ``deps``, ``params``, ...)."""
    return yaml.safe_load(Path(dvc_yaml).read_text())["stages"]


def entry_module(entry: dict) -> str:
    """The ``stages.<name>`` module a DVC stage's command runs (the last ``-m``: a
    ``stages._torchrun`` launcher comes before it)."""
    words = entry["cmd"].split()
    return words[len(words) - 1 - words[::-1].index("-m") + 1]


def code_deps(dvc_yaml: Path, module: str) -> list[str]:
    """The code paths (files or folders, relative to the project root) that ``dvc.yaml``
    declares for the stages running ``module``; every such stage must declare the same.

    Raises:
        KeyError: no stage runs ``module``.
        ValueError: two stages run it with different code deps.
    """
    found = {
        tuple(sorted(dep for dep in entry.get("deps", []) if dep.startswith(CODE_ROOTS)))
        for entry in stage_entries(dvc_yaml).values()
        if entry_module(entry) == module
    }
    if not found:
        raise KeyError(f"{dvc_yaml}: no stage runs {module}")
    if len(found) > 1:
        raise ValueError(f"{dvc_yaml}: the stages running {module} declare different code deps")
    return list(found.pop())


def params_keys(dvc_yaml: Path, module: str, section: str) -> list[str]:
    """The keys of ``section`` (relative to it) that ``dvc.yaml`` lists as params of the
    stages running ``module``; ``[""]`` when it lists the whole section."""
    keys = set()
    for entry in stage_entries(dvc_yaml).values():
        if entry_module(entry) == module:
            for key in entry.get("params", []):
                if key == section:
                    keys.add("")
                elif key.startswith(f"{section}."):
                    keys.add(key[len(section) + 1 :])
    return sorted(keys)


def code_fingerprint(root: Path, paths: list[str]) -> str:
    """Hash of the Python files under ``paths`` (relative to ``root``), in a fixed order."""
    digest = hashlib.sha256()
    for relative in sorted(paths):
        path = root / relative
        files = sorted(path.rglob("*.py")) if path.is_dir() else [path]
        for file in files:
            digest.update(str(file.relative_to(root)).encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()[:16]


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return names


def _module_file(root: Path, name: str) -> Path | None:
    base = root.joinpath(*name.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def import_closure(root: Path, module: str) -> set[Path]:
    """Every project file (under ``stages/`` or ``nphm_core/``) that ``module`` imports,
    directly or through others, at the top or inside functions; ``module``'s own included."""
    todo, seen = [module], set()
    while todo:
        path = _module_file(root, todo.pop())
        if path is None or path in seen:
            continue
        seen.add(path)
        for name in _imports(path):
            if name.split(".")[0] in ("stages", "nphm_core"):
                todo.append(name)
                parts = name.split(".")
                todo.extend(".".join(parts[:i]) for i in range(2, len(parts)))
    return seen


def launched_modules(entry: dict) -> list[str]:
    """The project modules a DVC stage's command runs with ``-m`` (a launcher such as
    ``stages._torchrun`` and the stage itself)."""
    words = entry["cmd"].split()
    return [module for flag, module in zip(words, words[1:]) if flag == "-m" and module.startswith("stages.")]


def runs_code(path: Path) -> bool:
    """Whether a module holds more than a docstring (a package's bare ``__init__.py`` does not)."""
    body = ast.parse(Path(path).read_text()).body
    return any(not (isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)) for node in body)


def code_assets(path: Path) -> list[str]:
    """The files (relative to the project root) a module lists in a top-level
    ``CODE_ASSETS = (...)`` of string literals: non-Python files its output depends on."""
    for node in ast.parse(Path(path).read_text()).body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "CODE_ASSETS" for t in node.targets):
            return [item.value for item in node.value.elts]
    return []


def stage_code_files(root: Path, entry: dict) -> list[str]:
    """Every project file a DVC stage's command imports (at any depth), and the assets those
    modules declare, relative to ``root``: ``stages/`` first, then ``nphm_core``, then the
    assets, each part sorted; modules that are a docstring alone are left out."""
    files = {path for module in launched_modules(entry) for path in import_closure(root, module)}
    names = {str(path.relative_to(root)) for path in files if runs_code(path)}
    names |= {asset for path in files for asset in code_assets(path)}
    return sorted(names, key=lambda name: (next(i for i, part in enumerate(CODE_ROOTS) if name.startswith(part)), name))
