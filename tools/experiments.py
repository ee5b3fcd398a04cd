"""Run the DVC experiments a protocol file names (``experiments/*.yaml``), one after another,
each in a checkout of its own, so that a killed run continues where it stopped.

    python -m tools.experiments experiments/ict-protocol.yaml          # make repro-ict
    python -m tools.experiments experiments/ablations.yaml --print     # the commands only

Each top-level key of the file is an experiment name; its entries are the params it sets
over ``params.yaml``, as dotted keys (``nphm.identity.hidden: 200``). Every key must exist
in ``params.yaml``, so a typo stops the run before it starts.

An experiment runs in a clone of the project's committed ``HEAD`` under
``.dvc/tmp/protocols/<name>/`` (sharing the project's DVC cache and viewer bundle; a
clone left at an earlier commit is moved to ``HEAD`` with the run's work kept): its
params are written into the clone's ``params.yaml`` (comments kept), ``dvc repro`` runs
it, and ``dvc exp save -n <name>`` records it. ``--at <commit>`` runs an earlier commit
instead: a protocol longer than a few sittings then finishes on the commit it started on
while stage code changes on ``HEAD`` (moving the checkout would rerun those stages). Not ``dvc exp run``: with ``--temp`` DVC's
run cache takes no stage with a ``persist: true`` output, and every stage but
``scan_manifest`` and ``train_pca`` persists its outputs (the per-scan runner reuses them,
training resumes from its checkpoint), so a killed temporary copy loses every finished
stage; in the workspace, ``dvc exp run`` first checks out every output with ``--force``,
which deletes the outputs of the stage that was killed (a training checkpoint, the scans a
per-scan stage had finished). ``dvc repro`` in a checkout of its own keeps both: the same
command run again skips each finished stage and the killed one continues where it stopped.
When the experiment is saved its Git ref is fetched into the project, where ``dvc exp
show`` lists it and ``tools.export_experiment`` reads it; run again, a finished experiment
is not rerun. Uncommitted changes are not part of the run. A param that names a file
outside the project (:data:`OUTSIDE_PATHS`) is passed as an absolute path when the
experiment reads it (and left as it is otherwise, so that it does not change the params of
stages that never read it).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import psutil
import ruamel.yaml
import yaml

from nphm_core.pipeline.atomic import atomic_path
from nphm_core.pipeline.errors import ParamsError, one_line
from nphm_core.pipeline.params import load_params_file

logger = logging.getLogger("experiments")

CHECKOUTS = Path(".dvc") / "tmp" / "protocols"
"""Where each experiment's checkout lies (``<this>/<name>/``), relative to the project root."""

SHARED_BUILDS = (Path("viewer") / "dist",)
"""Build outputs that git ignores and the stages read (the viewer bundle, the plots
template): linked from the project into each checkout."""

OUTSIDE_PATHS = {"data.ict_path": ("data.source", "ict")}
"""Params holding a path relative to the project root that may lie outside it -> the
(param, value) under which the pipeline reads the path."""


def read_protocol(path: Path, params: dict) -> dict[str, dict[str, object]]:
    """``{experiment: {dotted key: value}}`` from a protocol file, every key checked
    against ``params`` (the loaded ``params.yaml``).

    Raises:
        ParamsError: the file is unreadable, not a mapping of mappings, names an
            experiment in other characters than letters, digits and ``_ . -``, or a key
            ``params.yaml`` does not have (one line naming the file and the key).
    """
    try:
        protocol = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ParamsError(f"{path}: cannot read protocol ({one_line(error, 200)})") from None
    if not isinstance(protocol, dict) or not protocol or not all(isinstance(v, dict) for v in protocol.values()):
        raise ParamsError(f"{path}: a protocol maps each experiment name to its params (dotted keys)")
    for name, overrides in protocol.items():
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", str(name)):
            raise ParamsError(f"{path}: experiment name {name!r} is not letters, digits and _ . - (it names a Git ref and a folder)")
        for key in overrides:
            if not _has_key(params, str(key)):
                raise ParamsError(f"{path}: experiment {name!r} sets {key!r}, which params.yaml does not have")
    return protocol


def experiment_settings(overrides: dict[str, object], root: Path, params: dict) -> dict[str, object]:
    """The params one experiment writes over ``params.yaml``: ``overrides``, with each
    :data:`OUTSIDE_PATHS` param the experiment reads made absolute against ``root``."""
    settings = dict(overrides)
    for key, (switch, reading) in OUTSIDE_PATHS.items():
        value = _setting(settings, params, key)
        if _setting(settings, params, switch) == reading and value is not None and not Path(str(value)).is_absolute():
            settings[key] = str((root / str(value)).resolve())
    return settings


def write_settings(params_path: Path, settings: dict[str, object]) -> None:
    """Set each dotted key of ``settings`` in the YAML file ``params_path``, keeping its
    comments and order (as ``dvc exp run -S`` does); written atomically."""
    yaml_rt = ruamel.yaml.YAML()
    yaml_rt.width = 10_000
    document = yaml_rt.load(params_path.read_text())
    for key, value in settings.items():
        *parents, leaf = key.split(".")
        node = document
        for part in parents:
            node = node[part]
        node[leaf] = value
    with atomic_path(params_path) as partial, partial.open("w") as stream:
        yaml_rt.dump(document, stream)


def _flow(value: object) -> str:
    """A value in YAML flow style (``[a, b]``, ``true``, ``0.5``), for printing."""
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


class CheckoutError(RuntimeError):
    """An experiment's checkout cannot be made or is not the project's commit (one line)."""


def _run(command: list[str], cwd: Path) -> str:
    """``command``'s stdout, stripped; :class:`CheckoutError` naming it when it fails."""
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise CheckoutError(f"{shlex.join(command)} in {cwd}: {one_line(result.stderr or result.stdout, 300)}")
    return result.stdout.strip()


def prepare_checkout(root: Path, checkout: Path, head: str, dvc: str) -> None:
    """Make ``checkout`` a clone of ``root`` at commit ``head`` that shares ``root``'s DVC
    cache and :data:`SHARED_BUILDS`, unless it is one already; a checkout of an earlier
    commit is moved to ``head`` keeping the experiment's work (:func:`advance_checkout`).

    The clone is made beside ``checkout`` and renamed into place, so a killed preparation
    leaves no half-made checkout.

    Raises:
        CheckoutError: a git or dvc command failed, or a dvc process runs in ``checkout``.
    """
    if checkout.exists():
        at = _run(["git", "rev-parse", "HEAD"], checkout)
        if at != head:
            advance_checkout(checkout, at, head)
        return
    partial = checkout.with_name(checkout.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.parent.mkdir(parents=True, exist_ok=True)
    _run(["git", "clone", "-q", "--shared", "--no-checkout", str(root), str(partial)], root)
    _run(["git", "checkout", "-q", "--detach", head], partial)
    _run([dvc, "cache", "dir", "--local", _run([dvc, "cache", "dir"], root)], partial)
    for build in SHARED_BUILDS:
        if (root / build).exists():
            (partial / build).parent.mkdir(parents=True, exist_ok=True)
            (partial / build).symlink_to(root / build, target_is_directory=True)
    partial.rename(checkout)


def advance_checkout(checkout: Path, at: str, head: str) -> None:
    """Move ``checkout`` from commit ``at`` to ``head``, keeping what the experiment wrote.

    The tracked files the run changed (``dvc.lock``, metrics, reports) are kept as the run
    left them and its data (ignored by Git) stays; ``dvc repro`` then reruns exactly the
    stages whose code, params or deps differ at ``head``, and each per-item runner the items
    whose code changed. So a protocol longer than one sitting survives commits to the
    project meanwhile (docs, results, code of other stages) without starting over.

    Raises:
        CheckoutError: a dvc process still runs in ``checkout``, or a git command failed.
    """
    running = {pid for pid in _stage_lock_holders(checkout) if _runs(pid)}
    if running:
        raise CheckoutError(f"{checkout}: dvc processes {sorted(running)} run there; let them finish or stop them first")
    changed = _run(["git", "diff", "--name-only", "-z", "HEAD"], checkout).split("\0")
    # params.yaml is written afresh from the new commit's (it may have new keys)
    kept = {path: (checkout / path).read_bytes() for path in changed if path not in ("", "params.yaml") and (checkout / path).is_file()}
    # the clone shares the project's objects (--shared), so ``head`` is there to check out
    _run(["git", "checkout", "-q", "-f", "--detach", head], checkout)
    for path, data in kept.items():
        (checkout / path).parent.mkdir(parents=True, exist_ok=True)
        (checkout / path).write_bytes(data)
    logger.info("%s: moved from %s to %s, keeping the run's %d changed files", checkout, at[:10], head[:10], len(kept))


STAGE_LOCKS = Path(".dvc") / "tmp" / "rwlock"
"""DVC's record of the processes reading and writing each stage's paths, in a checkout."""


def _runs(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (psutil counts a zombie as existing)."""
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def _stage_lock_holders(checkout: Path) -> set[int]:
    """The pids in ``checkout``'s :data:`STAGE_LOCKS`; empty without the file.

    Raises:
        CheckoutError: the file is unreadable.
    """
    path = checkout / STAGE_LOCKS
    try:
        locks = json.loads(path.read_text())
        holders = [info for infos in locks.get("read", {}).values() for info in infos] + list(locks.get("write", {}).values())
        pids = {int(info["pid"]) for info in holders}
    except FileNotFoundError:
        return set()
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        raise CheckoutError(f"{path}: unreadable DVC stage lock ({one_line(error, 200)}); remove it if no dvc runs there") from None
    return pids


def clear_stale_stage_locks(checkout: Path) -> None:
    """Remove ``checkout``'s :data:`STAGE_LOCKS` when no process it names still runs.

    A ``dvc`` killed by a signal leaves its entries behind; DVC skips entries of
    processes that are gone, but a killed process whose parent died too stays a zombie
    where nothing reaps orphans (a container's init that does not), and DVC then refuses
    every later run as blocked by it. A lock held by a running process is left to DVC.
    """
    pids = _stage_lock_holders(checkout)
    if pids and not any(_runs(pid) for pid in pids):
        logger.info("%s: removing the stage locks of stopped dvc processes %s", checkout, sorted(pids))
        (checkout / STAGE_LOCKS).unlink()


def finished_ref(checkout: Path, head: str, name: str) -> str | None:
    """The Git ref of experiment ``name`` on baseline ``head`` in ``checkout``, or None
    while it has not finished (DVC names it ``refs/exps/<head[:2]>/<head[2:]>/<name>``)."""
    ref = f"refs/exps/{head[:2]}/{head[2:]}/{name}"
    listed = _run(["git", "for-each-ref", "--format=%(refname)", ref], checkout)
    return ref if listed == ref else None


def resolve_commit(root: Path, rev: str) -> str:
    """The full commit id of ``rev`` in ``root``.

    Raises:
        CheckoutError: ``rev`` names no commit there.
    """
    result = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"], cwd=root, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise CheckoutError(f"{root}: {rev!r} names no commit")
    return result.stdout.strip()


def params_at(root: Path, commit: str) -> dict:
    """``params.yaml`` as committed at ``commit`` in ``root``.

    Raises:
        ParamsError: the commit has no readable ``params.yaml``.
    """
    result = subprocess.run(["git", "show", f"{commit}:params.yaml"], cwd=root, capture_output=True, text=True, check=False)
    try:
        params = yaml.safe_load(result.stdout) if result.returncode == 0 else None
    except yaml.YAMLError as error:
        raise ParamsError(f"{root}: params.yaml at {commit[:10]} is not YAML ({one_line(error, 200)})") from None
    if not isinstance(params, dict):
        raise ParamsError(f"{root}: no params.yaml at {commit[:10]}")
    return params


def run_experiment(root: Path, name: str, settings: dict[str, object], dvc: str, env: dict[str, str], head: str | None = None) -> bool:
    """Run one experiment in its checkout at commit ``head`` (``root``'s ``HEAD`` when
    None), continuing from where it stopped, save it and fetch its ref into ``root``;
    False when ``dvc repro`` or ``dvc exp save`` failed.

    Raises:
        CheckoutError: the checkout cannot be made or runs another commit.
    """
    at_head = head is None
    head = _run(["git", "rev-parse", "HEAD"], root) if head is None else head
    if at_head and _run(["git", "status", "--porcelain", "--untracked-files=no"], root):
        logger.warning("%s: uncommitted changes are not part of experiment %s (it runs %s)", root, name, head[:10])
    checkout = root / CHECKOUTS / name
    prepare_checkout(root, checkout, head, dvc)
    if finished_ref(checkout, head, name) is None:
        logger.info("%s: running in %s", name, checkout)
        clear_stale_stage_locks(checkout)
        write_settings(checkout / "params.yaml", settings)
        for command in ([dvc, "repro"], [dvc, "exp", "save", "-n", name]):
            if subprocess.run(command, cwd=checkout, env=env, check=False).returncode != 0:
                return False
    else:
        logger.info("%s: finished on %s already (remove %s to run it again)", name, head[:10], checkout)
    ref = finished_ref(checkout, head, name)
    if ref is None:
        raise CheckoutError(f"{checkout}: dvc exp save finished without the ref of experiment {name}")
    _run(["git", "fetch", "-q", str(checkout), f"+{ref}:{ref}"], root)
    return True


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.experiments", description=__doc__.split("\n\n")[0])
    parser.add_argument("protocol", type=Path, help="a protocol file, e.g. experiments/ict-protocol.yaml")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root (a DVC repo)")
    parser.add_argument(
        "--at", metavar="COMMIT",
        help="run the experiments on this commit instead of HEAD (one started on an earlier commit finishes there)",
    )  # fmt: skip
    parser.add_argument("--print", action="store_true", help="print each experiment's checkout, params and commands instead of running them")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    root = args.root.resolve()
    try:
        head = None if args.at is None else resolve_commit(root, args.at)
        params = load_params_file(root / "params.yaml") if head is None else params_at(root, head)
        protocol = read_protocol(args.protocol, params)
    except (ParamsError, CheckoutError) as error:
        print(f"experiments: {error}", file=sys.stderr)
        raise SystemExit(1) from None
    bin_dir = Path(sys.executable).parent
    # the stages' commands call `python`: the one running this tool, whatever PATH says
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}"}
    for name, overrides in protocol.items():
        settings = experiment_settings(overrides, root, params)
        if args.print:
            flags = " ".join(f"{key}={_flow(value)}" for key, value in settings.items())
            print(f"{name}: in {root / CHECKOUTS / name}, params.yaml with {flags}; dvc repro && dvc exp save -n {name}")
            continue
        try:
            done = run_experiment(root, name, settings, str(bin_dir / "dvc"), env, head)
        except CheckoutError as error:
            print(f"experiments: {error}", file=sys.stderr)
            raise SystemExit(1) from None
        if not done:
            print(f"experiments: {name} failed; run the same command again to continue it from where it stopped", file=sys.stderr)
            raise SystemExit(1)


if __name__ == "__main__":
    main()
