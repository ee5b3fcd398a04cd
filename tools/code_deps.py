"""Write each DVC stage's code deps in ``dvc.yaml`` file by file, from what its command imports.

A stage whose deps named whole packages reran whenever any module of them changed: a
docstring in the evaluation report reran registration. Listing the files the stage's
modules import (``nphm_core.pipeline.stage_code.stage_code_files``) reruns exactly the stages
that run the changed code, and the per-item fingerprints hash the same list.

    python tools/code_deps.py           # rewrite dvc.yaml's code deps in place (atomically)
    python tools/code_deps.py --check   # exit 1, one line per stage out of date; 0 when none is

Only the code entries of each ``deps:`` list (``stages/...``, ``nphm_core/...``) are
replaced, where the first of them stood; data deps, comments and the rest of the file are
kept. A stage that reuses another's list (``deps: *anchor``) must import the same files.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from nphm_core.pipeline.atomic import atomic_path
from nphm_core.pipeline.stage_code import CODE_ROOTS, stage_code_files, stage_entries

ROOT = Path(__file__).resolve().parents[1]
DVC_YAML = ROOT / "dvc.yaml"

_STAGE = re.compile(r"^  (?P<name>[\w-]+):\s*$")
_DEPS = re.compile(r"^    deps:\s*(?P<ref>[&*][\w-]+)?\s*$")
_ITEM = re.compile(r"^      - (?P<value>\S+)\s*$")


def rewritten(text: str, wanted: dict[str, list[str]]) -> tuple[str, list[str]]:
    """(dvc.yaml ``text`` with every stage's code deps set to ``wanted[stage]``, the names
    of the stages whose code deps changed).

    Raises:
        ValueError: a stage shares another's deps by an alias but imports other files.
    """
    lines = text.splitlines(keepends=True)
    out, changed = [], []
    anchors: dict[str, str] = {}
    stage = None
    index = 0
    while index < len(lines):
        line = lines[index]
        if match := _STAGE.match(line):
            stage = match["name"]
        deps = _DEPS.match(line) if stage in wanted else None
        if not deps:
            out.append(line)
            index += 1
            continue
        out.append(line)
        index += 1
        ref = deps["ref"] or ""
        if ref.startswith("*"):
            owner = anchors[ref[1:]]
            if wanted[owner] != wanted[stage]:
                raise ValueError(f"{stage} shares {owner}'s deps ({ref}) but imports other code")
            continue
        if ref.startswith("&"):
            anchors[ref[1:]] = stage
        items = []
        while index < len(lines) and (item := _ITEM.match(lines[index])):
            items.append(item["value"])
            index += 1
        code = [value for value in items if value.startswith(CODE_ROOTS)]
        first = next((i for i, value in enumerate(items) if value.startswith(CODE_ROOTS)), 0)
        data = [value for value in items if not value.startswith(CODE_ROOTS)]
        values = data[:first] + wanted[stage] + data[first:]
        if code != wanted[stage]:
            changed.append(stage)
        out.extend(f"      - {value}\n" for value in values)
    return "".join(out), changed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="report stages out of date, change nothing")
    args = parser.parse_args(argv)
    wanted = {name: stage_code_files(ROOT, entry) for name, entry in stage_entries(DVC_YAML).items()}
    text, changed = rewritten(DVC_YAML.read_text(), wanted)
    if args.check:
        for stage in changed:
            print(f"{DVC_YAML.name}: {stage}: code deps are not the files it imports (run python tools/code_deps.py)")
        return 1 if changed else 0
    if changed:
        with atomic_path(DVC_YAML) as temporary:
            temporary.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
