"""The protocol files and the tool that runs them as DVC experiments."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
import yaml
from conftest import PROJECT_ROOT

from nphm_core.pipeline.errors import ParamsError
from nphm_core.pipeline.params import load_params_file
from tools.experiments import (
    CHECKOUTS,
    STAGE_LOCKS,
    CheckoutError,
    advance_checkout,
    clear_stale_stage_locks,
    experiment_settings,
    read_protocol,
    write_settings,
)

PARAMS = load_params_file(PROJECT_ROOT / "params.yaml")


@pytest.mark.parametrize("name", ["ict-protocol", "ablations"])
def test_each_committed_protocol_names_only_keys_params_yaml_has(name):
    protocol = read_protocol(PROJECT_ROOT / "experiments" / f"{name}.yaml", PARAMS)
    assert protocol and all(protocol.values())


def test_the_ict_protocol_reads_the_kit_by_an_absolute_path(tmp_path):
    protocol = read_protocol(PROJECT_ROOT / "experiments" / "ict-protocol.yaml", PARAMS)
    settings = experiment_settings(protocol["ict-protocol"], tmp_path, PARAMS)
    assert settings["data.ict_path"] == str((tmp_path / PARAMS["data"]["ict_path"]).resolve())
    assert settings["data.expressions"] == ["neutral_open", "smile", "brow_raise", "mouth_open", "jaw_left"]
    assert settings["train_identity.optimiser.steps"] == 2000


def test_an_experiment_on_another_source_leaves_the_kit_path_alone(tmp_path):
    """Setting data.ict_path where no stage reads it would change acquire's params and rerun
    every stage of an ablation for nothing."""
    overrides = {"nphm.identity.anchors": 12, "nphm.identity.symmetric": False}
    assert experiment_settings(overrides, tmp_path, PARAMS) == overrides


def test_settings_are_written_into_params_yaml_keeping_its_comments(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("# the data\ndata:\n  subjects: 1  # people\n  expressions: [neutral]\nsplit:\n  held_out: 1\n")
    write_settings(path, {"data.subjects": 40, "data.expressions": ["smile", "jaw_left"]})
    text = path.read_text()
    assert "# the data" in text and "# people" in text
    assert yaml.safe_load(text) == {"data": {"subjects": 40, "expressions": ["smile", "jaw_left"]}, "split": {"held_out": 1}}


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


def _toy_project(tmp_path: Path) -> tuple[Path, Path, Path, dict[str, str]]:
    """A DVC project of two stages whose outputs persist, as the project's do: ``first``
    appends to a counter file outside the project on each run; ``second`` writes half of its
    output folder, notes outside the project when it finds that half from an earlier start
    (as training finds its checkpoint), then waits for a flag file. Returns the project, the
    counter, the flag and an environment for git and the tool."""
    repo, runs, flag, resumed = tmp_path / "repo", tmp_path / "first_runs", tmp_path / "go", tmp_path / "second_resumed"
    repo.mkdir()
    (repo / "params.yaml").write_text("data:\n  subjects: 1\n")
    (repo / "first.py").write_text(f"open({str(runs)!r}, 'a').write('x')\nopen('one.txt', 'w').write('1')\n")
    (repo / "second.py").write_text(
        "import os, time\nos.makedirs('two', exist_ok=True)\n"
        f"if os.path.exists('two/half'):\n    open({str(resumed)!r}, 'w').write('1')\n"
        "open('two/half', 'w').write('h')\n"
        f"while not os.path.exists({str(flag)!r}):\n    time.sleep(0.05)\nopen('two/done', 'w').write('2')\n"
    )
    (repo / "dvc.yaml").write_text(
        "stages:\n"
        "  first:\n    cmd: python first.py\n    deps: [first.py]\n    params: [data.subjects]\n"
        "    outs: [{one.txt: {persist: true}}]\n"
        "  second:\n    cmd: python second.py\n    deps: [second.py, one.txt]\n    outs: [{two: {persist: true}}]\n"
    )
    (repo / "protocol.yaml").write_text("toy:\n  data.subjects: 2\n")
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}
    for command in (["git", "init", "-q"], [str(Path(sys.executable).with_name("dvc")), "init", "-q"], ["git", "add", "-A"], ["git", "commit", "-qm", "toy"]):
        subprocess.run(command, cwd=repo, env=env, check=True, capture_output=True, timeout=120)
    env["PYTHONPATH"] = str(PROJECT_ROOT)
    return repo, runs, flag, env


def test_the_project_stages_persist_their_outputs_as_the_toy_project_does():
    """The kill test below stands for the project only while its stages persist their
    outputs, which keeps them out of DVC's run cache (the reason for a checkout of its own)."""
    stages = yaml.safe_load((PROJECT_ROOT / "dvc.yaml").read_text())["stages"]
    kept_by_run_cache = {
        name
        for name, stage in stages.items()
        if not any(isinstance(out, dict) and any(o.get("persist") for o in out.values()) for out in stage.get("outs", []))
    }
    assert kept_by_run_cache == {"scan_manifest", "train_pca"}


def test_a_killed_experiment_run_again_continues_where_it_stopped(tmp_path):
    repo, runs, flag, env = _toy_project(tmp_path)
    tool = [sys.executable, "-m", "tools.experiments", str(repo / "protocol.yaml"), "--root", str(repo)]
    checkout = repo / CHECKOUTS / "toy"

    killed = subprocess.Popen(tool, cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 120
    while not (checkout / "two" / "half").exists() and time.monotonic() < deadline:
        time.sleep(0.1)  # until `first` is done and `second` has written half and waits for the flag
    os.killpg(killed.pid, signal.SIGKILL)
    killed.wait(timeout=60)
    assert runs.read_text() == "x", "first ran once before the kill"

    flag.write_text("")
    again = subprocess.run(tool, cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
    assert runs.read_text() == "x", "the run again kept first's outputs instead of running it"
    assert (tmp_path / "second_resumed").exists(), "second found the half it wrote before the kill"
    refs = subprocess.run(["git", "for-each-ref", "--format=%(refname)", "refs/exps/"], cwd=repo, capture_output=True, text=True).stdout
    assert refs.strip().endswith("/toy"), "the finished experiment's ref is in the project"
    saved = {path: subprocess.run(["git", "show", f"{refs.strip()}:{path}"], cwd=repo, capture_output=True, text=True).stdout for path in ("params.yaml", "dvc.lock")}
    assert "subjects: 2" in saved["params.yaml"]
    assert "path: two" in saved["dvc.lock"] and "subjects: 2" in saved["dvc.lock"], "the saved lock records both stages on the new params"

    third = subprocess.run(tool, cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert third.returncode == 0 and "finished" in third.stderr and runs.read_text() == "x"


def _write_stage_locks(checkout: Path, pids: list[int]) -> Path:
    """DVC's stage-lock file as ``dvc exp run`` leaves it, one read entry per pid."""
    path = checkout / STAGE_LOCKS
    path.parent.mkdir(parents=True)
    reads = {f"/x/stage_{pid}.py": [{"pid": pid, "cmd": "dvc exp run -n toy"}] for pid in pids}
    path.write_text(json.dumps({"read": reads, "write": {"/x/out": {"pid": pids[0], "cmd": "dvc exp run -n toy"}}}))
    return path


def test_stage_locks_of_a_zombie_and_of_a_gone_process_are_removed(tmp_path):
    """Where nothing reaps orphans, a killed dvc stays a zombie, and DVC (psutil.pid_exists)
    counts it as running: every later run was refused as blocked (CI's container)."""
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 30
    while psutil.Process(zombie.pid).status() != psutil.STATUS_ZOMBIE and time.monotonic() < deadline:
        time.sleep(0.05)
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    try:
        assert psutil.pid_exists(zombie.pid), "psutil counts the zombie as existing, as DVC's lock check does"
        path = _write_stage_locks(tmp_path, [zombie.pid, int(gone.stdout)])
        clear_stale_stage_locks(tmp_path)
        assert not path.exists()
    finally:
        zombie.wait()


def test_stage_locks_of_a_running_process_are_left_to_dvc(tmp_path):
    path = _write_stage_locks(tmp_path, [os.getpid()])
    clear_stale_stage_locks(tmp_path)
    assert path.exists()
    path.write_text('{"read": {"/x": [{"cmd": "no pid"}]}}')
    with pytest.raises(CheckoutError, match="unreadable DVC stage lock") as raised:
        clear_stale_stage_locks(tmp_path)
    assert str(path) in str(raised.value)


def test_a_checkout_of_an_earlier_commit_moves_on_rerunning_only_what_changed(tmp_path):
    """A protocol longer than a sitting outlives commits to the project: run again on a
    later commit, its checkout moves there, keeps the run's lock and outputs, and reruns
    only the stage whose code changed."""
    repo, runs, flag, env = _toy_project(tmp_path)
    flag.write_text("")
    tool = [sys.executable, "-m", "tools.experiments", str(repo / "protocol.yaml"), "--root", str(repo)]
    assert subprocess.run(tool, cwd=repo, env=env, capture_output=True, timeout=300).returncode == 0
    (repo / "second.py").write_text((repo / "second.py").read_text() + "# changed\n")
    (repo / "params.yaml").write_text("data:\n  subjects: 1\n  added: 3\n")
    subprocess.run(["git", "commit", "-qam", "changed"], cwd=repo, env=env, check=True, timeout=60)
    again = subprocess.run(tool, cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
    assert "moved from" in again.stderr and runs.read_text() == "x", "first kept, not rerun"
    assert (tmp_path / "second_resumed").exists(), "second, whose code changed, ran again"
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True).stdout.strip()
    ref = f"refs/exps/{head[:2]}/{head[2:]}/toy"
    saved = subprocess.run(["git", "show", f"{ref}:params.yaml"], cwd=repo, capture_output=True, text=True).stdout
    assert "subjects: 2" in saved and "added: 3" in saved, "the new commit's params with the protocol's settings"


def test_a_checkout_is_not_moved_under_a_running_dvc(tmp_path):
    _write_stage_locks(tmp_path, [os.getpid()])
    with pytest.raises(CheckoutError, match="run there") as raised:
        advance_checkout(tmp_path, "a" * 40, "b" * 40)
    assert str(tmp_path) in str(raised.value)


def test_a_protocol_run_at_an_earlier_commit_stays_there(tmp_path):
    """``--at`` pins a long protocol to the commit it started on: the project's later stage
    code neither moves the checkout nor reruns the stage it changed."""
    repo, runs, flag, env = _toy_project(tmp_path)
    flag.write_text("")
    started = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True).stdout.strip()
    (repo / "first.py").write_text((repo / "first.py").read_text() + "# changed\n")
    subprocess.run(["git", "commit", "-qam", "changed"], cwd=repo, env=env, check=True, timeout=60)
    tool = [sys.executable, "-m", "tools.experiments", str(repo / "protocol.yaml"), "--root", str(repo), "--at", started[:8]]
    for _ in range(2):
        run = subprocess.run(tool, cwd=repo, env=env, capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    checkout = repo / CHECKOUTS / "toy"
    at = subprocess.run(["git", "rev-parse", "HEAD"], cwd=checkout, capture_output=True, text=True).stdout.strip()
    assert at == started and "# changed" not in (checkout / "first.py").read_text()
    assert runs.read_text() == "x" and "finished" in run.stderr, "the second run found the experiment done"
    refs = subprocess.run(["git", "for-each-ref", "--format=%(refname)", "refs/exps/"], cwd=repo, capture_output=True, text=True).stdout
    assert refs.strip() == f"refs/exps/{started[:2]}/{started[2:]}/toy"


def test_a_protocol_at_an_unknown_commit_is_refused_in_one_line(tmp_path):
    repo, _, _, env = _toy_project(tmp_path)
    tool = [sys.executable, "-m", "tools.experiments", str(repo / "protocol.yaml"), "--root", str(repo), "--at", "no-such-rev"]
    run = subprocess.run(tool, cwd=repo, env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 1 and "'no-such-rev' names no commit" in run.stderr and run.stderr.count("\n") == 1
