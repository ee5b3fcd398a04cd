"""One process tree per run: a worker ends with its launcher; one run at a time per folder."""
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

from nphm_core.core.process import FolderBusy, hold_folder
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
        "import pathlib, time; from nphm_core.core.process import end_with_parent; "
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
