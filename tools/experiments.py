"""Run the DVC experiments a protocol file names (``experiments/*.yaml``), one after another.

    python -m tools.experiments experiments/ict-protocol.yaml          # make repro-ict
    python -m tools.experiments experiments/ablations.yaml --print     # the commands only

Each top-level key of the file is an experiment name; its entries are the params it sets
over ``params.yaml``, as dotted keys (``nphm.identity.hidden: 200``). Every key must exist
in ``params.yaml``, so a typo stops the run before it starts. Each experiment runs as
``dvc exp run --temp -n <name> -S key=value ...`` in a copy under ``.dvc/tmp/exps/``, so
a param that names a file outside the project (:data:`OUTSIDE_PATHS`) is passed as an
absolute path when the experiment reads it (and left as it is otherwise, so that it does
not change the params of stages that never read it).

A killed run does not continue where it stopped: DVC's run cache takes no stage with a
``persist: true`` output, and every stage but ``scan_manifest`` and ``train_pca``
persists its outputs (the per-scan runner reuses them), so the copy's finished stages are
lost with it. A protocol that must survive a kill runs as ``dvc exp run`` without
``--temp`` in a checkout of its own (``--print`` gives the command), where each finished
stage stays in the workspace and in its ``dvc.lock``.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from pathlib import Path

import yaml

from nphm_core.pipeline.errors import ParamsError, one_line
from nphm_core.pipeline.params import load_params_file

OUTSIDE_PATHS = {"data.ict_path": ("data.source", "ict")}
"""Params holding a path relative to the project root that may lie outside it -> the
(param, value) under which the pipeline reads the path."""


def read_protocol(path: Path, params: dict) -> dict[str, dict[str, object]]:
    """``{experiment: {dotted key: value}}`` from a protocol file, every key checked
    against ``params`` (the loaded ``params.yaml``).

    Raises:
        ParamsError: the file is unreadable, not a mapping of mappings, or names a key
            ``params.yaml`` does not have (one line naming the file and the key).
    """
    try:
        protocol = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ParamsError(f"{path}: cannot read protocol ({one_line(error, 200)})") from None
    if not isinstance(protocol, dict) or not protocol or not all(isinstance(v, dict) for v in protocol.values()):
        raise ParamsError(f"{path}: a protocol maps each experiment name to its params (dotted keys)")
    for name, overrides in protocol.items():
        for key in overrides:
            if not _has_key(params, str(key)):
                raise ParamsError(f"{path}: experiment {name!r} sets {key!r}, which params.yaml does not have")
    return protocol


def experiment_command(dvc: str, name: str, overrides: dict[str, object], root: Path, params: dict) -> list[str]:
    """The ``dvc exp run`` command line of one experiment."""
    settings = dict(overrides)
    for key, (switch, reading) in OUTSIDE_PATHS.items():
        value = _setting(settings, params, key)
        if _setting(settings, params, switch) == reading and value is not None and not Path(str(value)).is_absolute():
            settings[key] = str((root / str(value)).resolve())
    flags = [f"{key}={_flow(value)}" for key, value in settings.items()]
    return [dvc, "exp", "run", "--temp", "-n", name, *(arg for flag in flags for arg in ("-S", flag))]


def _flow(value: object) -> str:
    """A value as ``-S`` takes it: YAML flow style (``[a, b]``, ``true``, ``0.5``)."""
    return yaml.safe_dump(value, default_flow_style=True, width=10_000).strip().removesuffix("...").strip()


def _setting(overrides: dict[str, object], params: dict, key: str) -> object:
    """``key``'s value in the experiment: its override, else params.yaml's, else None."""
    if key in overrides:
        return overrides[key]
    return _lookup(params, key) if _has_key(params, key) else None


def _lookup(params: dict, key: str) -> object:
    node: object = params
    for part in key.split("."):
        node = node[part]  # type: ignore[index]
    return node


def _has_key(params: dict, key: str) -> bool:
    try:
        _lookup(params, key)
    except (KeyError, TypeError):
        return False
    return True


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.experiments", description=__doc__.split("\n\n")[0])
    parser.add_argument("protocol", type=Path, help="a protocol file, e.g. experiments/ict-protocol.yaml")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root (a DVC repo)")
    parser.add_argument("--print", action="store_true", help="print the dvc commands instead of running them")
    args = parser.parse_args(argv)
    root = args.root.resolve()
    try:
        params = load_params_file(root / "params.yaml")
        protocol = read_protocol(args.protocol, params)
    except ParamsError as error:
        print(f"experiments: {error}", file=sys.stderr)
        raise SystemExit(1) from None
    bin_dir = Path(sys.executable).parent
    # the stages' commands call `python`: the one running this tool, whatever PATH says
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}"}
    for name, overrides in protocol.items():
        command = experiment_command(str(bin_dir / "dvc"), name, overrides, root, params)
        if args.print:
            print(shlex.join(command))
            continue
        if subprocess.run(command, cwd=root, env=env, check=False).returncode != 0:
            print(f"experiments: {name} failed; run the same command again to continue it", file=sys.stderr)
            raise SystemExit(1)


if __name__ == "__main__":
    main()
