"""The training loop: learning, resume after a kill, NaN stop, bad sample chunks, torchrun."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import PROJECT_ROOT
from toy_training import identity_trainer, sphere_project

from nphm_core.models.sample_sdf import SubjectSamples
from nphm_core.models.train_identity import IDENTITY_TERMS, load_identity_data
from nphm_core.models.training import TrainingError
from nphm_core.pipeline import atomic
from nphm_core.pipeline.errors import WriteError


@pytest.fixture(scope="module")
def spheres(tmp_path_factory):
    return sphere_project(tmp_path_factory.mktemp("spheres"))


def test_a_short_run_lowers_every_loss_term(spheres, tmp_path):
    """Every data term and the total fall; the code-norm regulariser is the exception by
    design: codes start near zero (N(0, 0.1 / sqrt(D))) and must grow to tell subjects apart."""
    layout, subjects = spheres
    trainer, objective, _ = identity_trainer(layout, subjects, tmp_path, steps=60)
    result = trainer.run(objective)
    names = [*IDENTITY_TERMS, "total"]
    first = {name: np.mean([entry[name] for entry in result.history[:5]]) for name in names}
    last = {name: np.mean([entry[name] for entry in result.history[-5:]]) for name in names}
    lowered = {name: last[name] < first[name] for name in names if name != "code"}
    assert all(lowered.values()), {name: (first[name], last[name]) for name in names}
    assert last["code"] > first["code"]
    assert (tmp_path / "dvclive" / "plots" / "metrics" / "loss" / "surface.tsv").exists()


class Killed(Exception):
    pass


def test_a_killed_run_resumes_to_the_same_result(spheres, tmp_path):
    layout, subjects = spheres
    straight, objective, _ = identity_trainer(layout, subjects, tmp_path / "straight", steps=10)
    straight.run(objective)

    def kill_at_seven(step: int) -> None:
        if step == 7:
            raise Killed

    interrupted, objective, _ = identity_trainer(layout, subjects, tmp_path / "resumed", steps=10)
    with pytest.raises(Killed):
        interrupted.run(objective, on_step=kill_at_seven)
    assert torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=False)["step"] == 4
    resumed, objective, _ = identity_trainer(layout, subjects, tmp_path / "resumed", steps=10)
    result = resumed.run(objective)
    assert result.resumed_from == 4
    for name, value in straight.network.state_dict().items():
        assert torch.equal(value, resumed.network.state_dict()[name]), name
    assert torch.equal(straight.codes.weight, resumed.codes.weight)
    assert [e["total"] for e in straight.history] == [e["total"] for e in resumed.history]


def test_more_steps_continue_a_finished_run_to_the_longer_schedules_result(spheres, tmp_path):
    """6 steps, then the schedule raised to 10: training continues at step 6 and ends where
    an uninterrupted 10-step run ends, a learning-rate halving (every 4 steps) included."""
    layout, subjects = spheres
    straight, objective, _ = identity_trainer(layout, subjects, tmp_path / "straight", steps=10, halve_every=4)
    straight.run(objective)
    short, objective, _ = identity_trainer(layout, subjects, tmp_path / "extended", steps=6, halve_every=4)
    short.run(objective)
    extended, objective, _ = identity_trainer(layout, subjects, tmp_path / "extended", steps=10, halve_every=4)
    result = extended.run(objective)
    assert result.resumed_from == 6
    for name, value in straight.network.state_dict().items():
        assert torch.equal(value, extended.network.state_dict()[name]), name
    assert torch.equal(straight.codes.weight, extended.codes.weight)
    shorter, objective, _ = identity_trainer(layout, subjects, tmp_path / "extended", steps=3, halve_every=4)
    assert shorter.run(objective).resumed_from == 0  # a state past the schedule's end is not wound back


def test_a_nan_loss_stops_with_the_step_and_term_and_keeps_the_checkpoint(spheres, tmp_path):
    layout, subjects = spheres
    trainer, objective, _ = identity_trainer(layout, subjects, tmp_path, steps=10)

    def poisoned(step: int) -> dict:
        terms = objective(step)
        if step == 5:  # the sixth step
            terms["eikonal"] = terms["eikonal"] * float("nan")
        return terms

    with pytest.raises(
        TrainingError,
        match=r"step 6: loss term 'eikonal' is nan; stopped, last good checkpoint .*checkpoint.pt \(step 4\)",
    ):
        trainer.run(poisoned)
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=False)["step"] == 4


def test_a_checkpoint_that_cannot_be_written_on_a_full_disk_names_the_file(spheres, tmp_path, monkeypatch):
    """torch reports a full disk as ``RuntimeError: [enforce fail at inline_container.cc]``:
    the run ends with a WriteError naming the checkpoint and saying so; the last one stays."""
    layout, subjects = spheres
    trainer, objective, _ = identity_trainer(layout, subjects, tmp_path, steps=10)
    real_save = torch.save

    def full_after_first(state, path, *args, **kwargs):
        if state["step"] > 4:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 409600 vs 297952")
        real_save(state, path, *args, **kwargs)

    monkeypatch.setattr(torch, "save", full_after_first)
    monkeypatch.setattr(atomic, "_disk_full", lambda folder: True)
    with pytest.raises(WriteError, match=r"checkpoint\.pt: cannot write \(disk full\)$"):
        trainer.run(objective)
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=False)["step"] == 4
    assert not list(tmp_path.glob(".checkpoint.*"))  # no temporary left behind


def test_missing_or_corrupt_sample_chunks_name_the_file(spheres, tmp_path):
    layout, subjects = spheres
    chunk = layout.surface_samples(subjects[0], "face")
    original = chunk.read_bytes()
    try:
        chunk.write_bytes(original[:100])
        with pytest.raises(TrainingError, match=f"{chunk}: corrupt sample chunk"):
            load_identity_data(layout, subjects)
        chunk.unlink()
        with pytest.raises(TrainingError, match=f"{chunk}: missing sample chunk"):
            load_identity_data(layout, subjects)
    finally:
        chunk.write_bytes(original)
    samples = SubjectSamples(layout, subjects[1])
    pairs = np.load(layout.expression_pairs(subjects[1]))
    pairs[1, 5, 0] = np.nan
    np.save(layout.expression_pairs(subjects[1]), pairs)
    with pytest.raises(ValueError, match="non-finite values"):
        SubjectSamples(layout, subjects[1]).training_pairs(1, len(pairs[1]) - 1, np.random.default_rng(0))
    assert samples.held_back_pairs(0).shape == (100, 6)


DDP_SCRIPT = Path(__file__).parents[1] / "ddp_training_run.py"


def _curve(root: Path, processes: int, out: Path) -> list[float]:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=f"{PROJECT_ROOT}{os.pathsep}{DDP_SCRIPT.parent}")
    torchrun = Path(sys.executable).parent / "torchrun"
    command = [str(torchrun), "--standalone", f"--nproc-per-node={processes}", str(DDP_SCRIPT), str(root), str(out)]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(out.read_text())


def test_two_torchrun_processes_give_the_one_process_loss_curve(spheres, tmp_path):
    layout, _ = spheres
    single = _curve(layout.root, 1, tmp_path / "one.json")
    double = _curve(layout.root, 2, tmp_path / "two.json")
    assert len(single) == len(double) == 6
    np.testing.assert_allclose(double, single, rtol=1e-4)
    assert single[-1] < single[0]


PINNED_SCRIPT = Path(__file__).parents[1] / "pinned_training_run.py"
BUSY_LOOP = "import time\nend = time.monotonic() + 120\nwhile time.monotonic() < end:\n    pass"


def _pinned_training(root: Path, out: Path, threads: int) -> dict[str, bytes]:
    """A training run in a process of its own: its checkpoint's and log's bytes."""
    env = dict(os.environ, PYTHONPATH=f"{PROJECT_ROOT}{os.pathsep}{PINNED_SCRIPT.parent}")
    result = subprocess.run([sys.executable, str(PINNED_SCRIPT), str(root), str(out), str(threads)], env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return {str(path.relative_to(out)): path.read_bytes() for path in sorted(out.rglob("*")) if path.is_file()}


def test_training_writes_the_same_bytes_twice_and_beside_a_busy_machine(spheres, tmp_path):
    """With base.threads pinned (2 here, so that sums do split over threads), a run alone, a
    second run, and a run while two busy loops take every core write the same checkpoint
    and the same log, byte for byte."""
    layout, _ = spheres
    alone = _pinned_training(layout.root, tmp_path / "alone", 2)
    again = _pinned_training(layout.root, tmp_path / "again", 2)
    busy = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(2)]
    try:
        loaded = _pinned_training(layout.root, tmp_path / "loaded", 2)
    finally:
        for process in busy:
            process.kill()
            process.wait()
    assert "checkpoint.pt" in alone and any(name.endswith(".tsv") for name in alone)
    assert again == alone
    assert loaded == alone


def test_a_training_stage_without_its_identity_model_exits_with_one_line(tmp_path):
    """train_expression on an empty project root: status 1 and one stderr line naming the
    missing identity model (the training session's error path)."""
    result = subprocess.run(
        [sys.executable, "-m", "stages.train_expression", "--root", str(tmp_path), "--params", "params.yaml"],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 1, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("train_expression:")]
    assert len(lines) == 1, result.stderr
    assert "identity model of 'nphm' missing or unreadable" in lines[0] and str(tmp_path) in lines[0]
    assert "Traceback" not in result.stderr
