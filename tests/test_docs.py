"""Every command and Python block of README.md and docs/ works as written.

A block is marked, in the comment line just above it, with how it is checked:

- ``<!-- check: run -->``: each command runs from the project root and exits 0;
- ``<!-- check: tests/<file>.py ... -->``: that test file runs it (and names the page);
- ``<!-- check: parse; <why it cannot run here> -->``: each command is checked against the
  project as far as it goes without running: the CLI parses its arguments, the `make`
  target, the DVC stages, files and params keys exist; a Python block compiles and its
  imports resolve.
"""

from __future__ import annotations

import argparse
import ast
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from conftest import PROJECT_ROOT

PAGES = [PROJECT_ROOT / "README.md", *sorted((PROJECT_ROOT / "docs").glob("*.md"))]
_BLOCK = re.compile(r"^(?:<!-- check: (?P<check>.*?) -->\n)?```(?P<language>bash|python)\n(?P<body>.*?)^```$", re.MULTILINE | re.DOTALL)


def blocks() -> list[tuple[str, str, str | None, str]]:
    """(page, language, check or None, body) of every bash and python block."""
    out = []
    for page in PAGES:
        for found in _BLOCK.finditer(page.read_text()):
            out.append((page.relative_to(PROJECT_ROOT).as_posix(), found["language"], found["check"], found["body"]))
    return out


def commands(body: str) -> list[list[str]]:
    """Each command of a bash block as its words (comments dropped, `&&` chains split)."""
    out = []
    for line in body.splitlines():
        current: list[str] = []
        for word in [*shlex.split(line, comments=True), "&&"]:
            if word != "&&":
                current.append(word)
            elif current:
                out.append(current)
                current = []
    return out


class _Parsed(Exception):
    """Raised in place of running a CLI once its arguments have parsed."""


def parse_python_module(module: str, argv: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """Import ``module`` and parse ``argv`` with its own parser, stopping before it runs."""
    parse = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        parse(self, args, namespace)
        raise _Parsed

    with monkeypatch.context() as patched:
        patched.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
        main = __import__(module, fromlist=["main"]).main
        with pytest.raises(_Parsed):
            main(argv)


def check_dvc(argv: list[str]) -> None:
    from dvc.cli import parse_args

    parsed = parse_args(argv)
    stages = yaml.safe_load((PROJECT_ROOT / "dvc.yaml").read_text())["stages"]
    for target in getattr(parsed, "targets", None) or []:
        if argv[0] in ("metrics", "plots"):  # their targets are files a stage writes
            declared = {next(iter(o)) if isinstance(o, dict) else o for e in stages.values() for o in e.get("outs", [])}
            assert target in declared, f"dvc {argv[0]}: no stage writes {target!r}"
        else:
            assert target in stages, f"dvc {argv[0]}: no stage {target!r} in dvc.yaml"
    params = yaml.safe_load((PROJECT_ROOT / "params.yaml").read_text())
    for assignment in getattr(parsed, "set_param", None) or []:
        key = assignment.split("=", 1)[0]
        node = params
        for part in key.split("."):
            assert isinstance(node, dict) and part in node, f"dvc -S {key}: not a params.yaml key"
            node = node[part]


def check_command(words: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    program, *argv = words
    if program.endswith("python") and argv[:1] == ["-m"]:
        parse_python_module(argv[1], argv[2:], monkeypatch)
    elif program.endswith("dvc"):
        check_dvc(argv)
    elif program == "make":
        makefile = (PROJECT_ROOT / "Makefile").read_text()
        for target in argv:
            assert re.search(rf"^{re.escape(target)}:", makefile, re.MULTILINE), f"make {target}: no such target"
    elif program == "git" and argv[:1] == ["checkout"]:
        for path in argv[1:]:
            assert (PROJECT_ROOT / path).exists(), f"git checkout {path}: not in the project"
    else:
        raise AssertionError(f"{' '.join(words)}: no way to check this command; mark its block")


def check_python(body: str, page: str) -> None:
    tree = ast.parse(body, page)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            exec(compile(ast.Module([node], type_ignores=[]), page, "exec"), {})


@pytest.mark.parametrize(("page", "language", "check", "body"), blocks(), ids=lambda v: str(v)[:40])
def test_every_documented_block_is_checked(page, language, check, body, monkeypatch):
    assert check, f"{page}: a {language} block without a `<!-- check: ... -->` line:\n{body}"
    if check == "run":
        assert language == "bash", f"{page}: only bash blocks run as they are"
        binaries = Path(sys.executable).parent
        for words in commands(body):
            program = str(binaries / Path(words[0]).name) if words[0].startswith(".venv/bin/") else words[0]
            done = subprocess.run([program, *words[1:]], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=120)
            assert done.returncode == 0, f"{page}: `{' '.join(words)}` exited {done.returncode}: {done.stderr[-2000:]}"
    elif check.startswith("tests/"):
        test_file = PROJECT_ROOT / check.split()[0]
        assert test_file.is_file() and page in test_file.read_text(), f"{page}: {test_file.name} does not name this page"
    else:
        why = check.removeprefix("parse;").strip()
        assert check.startswith("parse;") and len(why.split()) >= 3, f"{page}: {check!r} says neither how nor why"
        if language == "python":
            check_python(body, page)
        else:
            for words in commands(body):
                check_command(words, monkeypatch)


def test_the_block_check_fails_on_a_wrong_command(monkeypatch):
    with pytest.raises(SystemExit):
        check_command([".venv/bin/python", "-m", "tools.head_model", "sample", "out/", "--no-such-flag"], monkeypatch)
    with pytest.raises(AssertionError, match="no stage"):
        check_command([".venv/bin/dvc", "repro", "rendr"], monkeypatch)
    with pytest.raises(AssertionError, match="not a params.yaml key"):
        check_command([".venv/bin/dvc", "exp", "run", "-S", "data.sorce=ict"], monkeypatch)
    with pytest.raises(AssertionError, match="no such target"):
        check_command(["make", "reprodcue"], monkeypatch)
    with pytest.raises(ImportError):
        check_python("from nphm_core.api import NoSuchThing\n", "page.md")
