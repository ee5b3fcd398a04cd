"""One process tree per run: a worker ends with its launcher, a stop signal ends a run in one
line, one run at a time per folder."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest
from conftest import PROJECT_ROOT

from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.params import ExecutorParams
from nphm_core.pipeline.process import FolderBusy, hold_folder
from nphm_core.pipeline.runner import read_record, run_stage
from stages._training import training_session


def test_a_held_folder_refuses_a_second_holder_until_it_is_released(tmp_path):
    folder = tmp_path / "data" / "train_identity"
    with hold_folder(folder):
        with pytest.raises(FolderBusy, match="train_identity: another run is writing here"):
            with hold_folder(folder):
                pass
    with hold_folder(folder):  # released with the block
        pass


def test_a_second_training_run_on_the_same_folder_stops_with_one_line(tmp_path, capsys):
    context = types.SimpleNamespace(base=types.SimpleNamespace(device="cpu"))
    with hold_folder(tmp_path):
        with pytest.raises(SystemExit) as stopped:
            with training_session("train_identity", context, tmp_path):
                pytest.fail("the second run must not start")
    assert stopped.value.code == 1
    message = capsys.readouterr().err.strip()
    assert "\n" not in message and message.startswith(f"train_identity: {tmp_path}: another run")


def _alive(pid: int) -> bool:
    """Running (a zombie nobody reaped counts as ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signals are Linux's prctl")
def test_a_worker_in_its_own_session_ends_when_its_launcher_is_killed(tmp_path):
    """As torchrun does: the worker is started in a new session; kill -9 the launcher."""
    armed = tmp_path / "armed"
    worker = (
        "import pathlib, time; from nphm_core.pipeline.process import end_with_parent; "
        f"end_with_parent(); pathlib.Path({str(armed)!r}).write_text('1'); time.sleep(120)"
    )
    launcher = (
        "import subprocess, sys, time; "
        f"child = subprocess.Popen([sys.executable, '-c', {worker!r}], start_new_session=True); "
        "print(child.pid, flush=True); time.sleep(120)"
    )
    parent = subprocess.Popen([sys.executable, "-c", launcher], stdout=subprocess.PIPE, text=True, cwd=PROJECT_ROOT)
    child = int(parent.stdout.readline())
    try:
        deadline = time.monotonic() + 30
        while not armed.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert armed.exists() and _alive(child)
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 10
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child)
    finally:
        if _alive(child):
            os.kill(child, signal.SIGKILL)


# A stage of six items on two workers: two finish at once, the others take two minutes each
# (each says it started by writing its pid), so a signal arrives with items running.
SLOW_STAGE = """
import os, sys, time
from pathlib import Path
from nphm_core.pipeline.layout import Layout, ScanId
from nphm_core.pipeline.params import ExecutorParams
from nphm_core.pipeline.runner import run_stage
from stages._common import stage_main

ROOT = Path(sys.argv[1])

def work(item):
    if item.expression != "quick":
        (ROOT / "pids").mkdir(exist_ok=True)
        (ROOT / "pids" / str(os.getpid())).write_text(str(item))
        time.sleep(120)
    return {"done": 1}

@stage_main
def main(argv):
    items = [ScanId(str(n), "quick" if n < 2 else "slow") for n in range(6)]
    run_stage("slow", Layout(ROOT), work, "fp", ExecutorParams(workers=2), items=items)

if __name__ == "__main__":
    main(None)
"""


def _start_slow_stage(tmp_path: Path) -> tuple[Path, Path]:
    script = tmp_path / "slow.py"
    script.write_text(SLOW_STAGE)
    root = tmp_path / "project"
    root.mkdir()
    return script, root


def _wait_for(condition, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.05)
    return condition()


def _running_workers(root: Path) -> list[int]:
    return [int(path.name) for path in (root / "pids").glob("*")] if (root / "pids").exists() else []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signals are Linux's prctl")
@pytest.mark.parametrize("signal_number", [signal.SIGTERM, signal.SIGINT])
def test_a_stopped_stage_says_so_in_one_line_and_takes_its_workers_with_it(tmp_path, signal_number):
    script, root = _start_slow_stage(tmp_path)
    stage = subprocess.Popen(
        [sys.executable, str(script), str(root)], cwd=PROJECT_ROOT, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(PROJECT_ROOT)},
    )
    layout = Layout(root)
    quick = [layout.record("slow", ScanId(str(n), "quick")) for n in range(2)]
    try:
        assert _wait_for(lambda: len(_running_workers(root)) == 2 and all(p.exists() for p in quick), 60), "no slow item started"
        workers = _running_workers(root)
        stage.send_signal(signal_number)
        stage.wait(timeout=20)
        err = stage.stderr.read()
        assert stage.returncode == 128 + signal_number
        assert "Traceback" not in err, err
        assert err.strip().splitlines()[-1] == f"slow: stopped by {signal.Signals(signal_number).name}; finished items are kept for the next run"
        assert _wait_for(lambda: not any(_alive(pid) for pid in workers), 10), "a worker outlived its stage"
        assert [read_record(layout, path).status for path in quick] == ["ok", "ok"]
        assert not list(layout.stage_dir("slow").rglob(".*.tmp*"))
    finally:
        stage.kill()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signals are Linux's prctl")
def test_a_stage_ends_when_the_process_that_started_it_is_killed(tmp_path):
    """As `kill -9` of `dvc repro` leaves it: the stage and its workers end with it."""
    script, root = _start_slow_stage(tmp_path)
    log = tmp_path / "stage.err"
    launcher = (
        "import subprocess, sys, time; "
        f"child = subprocess.Popen([sys.executable, {str(script)!r}, {str(root)!r}], stderr=open({str(log)!r}, 'w')); "
        "print(child.pid, flush=True); time.sleep(300)"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", launcher], stdout=subprocess.PIPE, text=True, cwd=PROJECT_ROOT,
        env={**os.environ, "PYTHONPATH": str(PROJECT_ROOT)},
    )
    stage = int(parent.stdout.readline())
    try:
        assert _wait_for(lambda: len(_running_workers(root)) == 2, 60), "the slow items never started"
        workers = _running_workers(root)
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        assert _wait_for(lambda: not _alive(stage) and not any(_alive(pid) for pid in workers), 20), "the stage outlived dvc"
        assert log.read_text().strip().splitlines()[-1] == "slow: stopped by SIGTERM; finished items are kept for the next run"
    finally:
        for pid in (stage, *_running_workers(root)):
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_a_second_run_of_a_stage_stops_at_once_and_a_stopped_runs_leftovers_go(tmp_path):
    layout = Layout(tmp_path)
    items = [ScanId("0", "neutral")]
    with hold_folder(layout.stage_dir("toy")):
        with pytest.raises(FolderBusy, match="another run is writing here"):
            run_stage("toy", layout, dict, "fp", ExecutorParams(workers=1), items=items)
    leftover = layout.scan_dir("toy", items[0]) / ".scan.k2j4x9.tmp.ply"
    leftover.parent.mkdir(parents=True)
    leftover.write_bytes(b"half a mesh")
    run_stage("toy", layout, _nothing, "fp", ExecutorParams(workers=1), items=items)
    assert not leftover.exists()


def _nothing(item: ScanId) -> dict:
    return {}


TRAINER = """
import os, sys, time
from pathlib import Path
Path(sys.argv[1], str(os.getpid())).write_text("training")
time.sleep(120)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signals are Linux's prctl")
def test_torchrun_as_the_stages_run_it_stops_in_one_line_and_ends_with_its_launcher(tmp_path):
    trainer = tmp_path / "trainer.py"
    trainer.write_text(TRAINER)
    pids = tmp_path / "pids"
    pids.mkdir()
    command = [sys.executable, "-m", "stages._torchrun", "--standalone", "--nproc-per-node=1", str(trainer), str(pids)]
    run = subprocess.Popen(command, cwd=PROJECT_ROOT, stderr=subprocess.PIPE, text=True)
    try:
        assert _wait_for(lambda: any(pids.iterdir()), 60), "the trainer never started"
        trainers = [int(path.name) for path in pids.iterdir()]
        run.send_signal(signal.SIGTERM)
        run.wait(timeout=60)
        err = run.stderr.read()
        assert run.returncode == 128 + signal.SIGTERM and "Traceback" not in err, err
        assert err.strip().splitlines()[-1] == "training: stopped by SIGTERM; the next run resumes from the last checkpoint"
        assert _wait_for(lambda: not any(_alive(pid) for pid in trainers), 10)
    finally:
        run.kill()

    for path in pids.iterdir():
        path.unlink()
    launcher = f"import subprocess, sys, time; child = subprocess.Popen({command!r}); print(child.pid, flush=True); time.sleep(300)"
    parent = subprocess.Popen([sys.executable, "-c", launcher], stdout=subprocess.PIPE, text=True, cwd=PROJECT_ROOT)
    torchrun = int(parent.stdout.readline())
    try:
        assert _wait_for(lambda: any(pids.iterdir()), 60), "the trainer never started"
        trainers = [int(path.name) for path in pids.iterdir()]
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        assert _wait_for(lambda: not _alive(torchrun) and not any(_alive(pid) for pid in trainers), 60), "torchrun outlived dvc"
    finally:
        for pid in (torchrun, *(int(path.name) for path in pids.iterdir())):
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
