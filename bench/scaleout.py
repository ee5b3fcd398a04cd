"""Benchmark the cluster layout: a per-scan stage in one process, on a local pool and on
Dask; identity training under ``torchrun``; the paper's 3,700 scans projected on N workers.

The ``render`` stage's work (:class:`~nphm_core.frontend.steps.RenderStep`, the project's
render params, on the scans in ``data/acquire``) runs through
:func:`~nphm_core.pipeline.runner.run_stage` over the same scans three ways: in-process
(``workers: 1``), a local pool of 2 workers, and Dask (``scheduler``: a ``dask scheduler``
and two ``dask worker`` processes, each one process of one thread behind its nanny, that
the benchmark starts and stops). ``--scheduler`` (default: ``base.executor.scheduler`` of
params.yaml) points the Dask run at that cluster instead and starts nothing; its workers
must see ``--workdir`` and this project at the same paths. Each run writes into a fresh
project root under ``--workdir`` whose ``data/acquire`` links to the project's, so the
project's ``data/`` is only read.

Identity training times ``--steps`` steps of the default NPHM identity network
(params.yaml's ``nphm.identity`` and ``train_identity``, the global batch split among the
processes) on the project's sampled subjects, under ``torchrun --standalone`` with 1 and
with 2 processes of 1 thread each.

    python -m bench.scaleout --out bench/results/scaleout.json [--scans 24] [--steps 60] [--scheduler tcp://host:8786]
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import logging
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from nphm_core.frontend.steps import RenderStep
from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.layout import Layout
from nphm_core.pipeline.params import BaseParams, ExecutorParams, load_params_file, parse_section
from nphm_core.pipeline.runner import ItemRecord, fingerprint, read_report, run_stage
from nphm_core.pipeline.threads import pin_threads
from nphm_core.scans.render import RenderParams

logger = logging.getLogger("bench.scaleout")

PROJECT = Path(__file__).resolve().parents[1]
WORKERS = 2
THREADS = 1
PAPER_SCANS, PAPER_SUBJECTS = 3700, 255
PROJECTED_WORKERS = (1, 2, 8, 32, 128)
PER_SCAN_STAGES = ("render", "landmarks", "backproject", "rigid_align", "arap_refine")
PER_SUBJECT_STAGES = ("flame_fit",)
TRAINING_INPUTS = ("acquire", "arap_refine", "sample_sdf")


def project_copy(folder: Path, stages: tuple[str, ...]) -> Layout:
    """A fresh project root whose ``data/<stage>`` link to the project's (read only)."""
    layout, project = Layout(folder), Layout(PROJECT)
    for stage in stages:
        layout.stage_dir(stage).parent.mkdir(parents=True, exist_ok=True)
        layout.stage_dir(stage).symlink_to(project.stage_dir(stage), target_is_directory=True)
    return layout


# The per-scan stage ---------------------------------------------------------------------------
def render_run(executor: ExecutorParams, scans: int, folder: Path) -> tuple[float, list[ItemRecord]]:
    """``render`` over the first ``scans`` scans on ``executor`` in a fresh root: wall seconds, records."""
    layout = project_copy(folder, ("acquire",))
    items = [record.item_id for record in read_report(layout, "acquire").records if record.ok][:scans]
    params = parse_section(load_params_file(PROJECT / "params.yaml"), "render", RenderParams)
    start = time.perf_counter()
    report = run_stage("render", layout, RenderStep(layout, params), fingerprint(params, "bench"), executor, items=items)
    return time.perf_counter() - start, report.records


def time_stage(executor: ExecutorParams, scans: int, folder: Path, slots: int) -> dict:
    """``render`` on ``executor``: a warm-up run of one scan per slot (the first item of a fresh
    worker loads what the work imports lazily), then the timed run of ``scans`` scans."""
    warm_up, _ = render_run(executor, slots, folder / "warm_up")
    wall, records = render_run(executor, scans, folder / "timed")
    work = float(sum(record.seconds or 0.0 for record in records))
    return {
        "scans": len(records), "failed": sum(not record.ok for record in records), "slots": slots,
        "warm_up_seconds": warm_up, "wall_seconds": wall, "work_seconds": work, "scans_per_second": len(records) / wall,
        "work_seconds_per_scan": work / len(records),
        "overhead_seconds_per_scan": (slots * wall - work) / len(records),
    }  # fmt: skip


@contextlib.contextmanager
def local_cluster(workers: int, folder: Path) -> Iterator[str]:
    """A ``dask scheduler`` and ``workers`` ``dask worker`` processes (1 process, 1 thread
    each, this project first on their path), in process groups of their own, all stopped
    on the way out."""
    folder.mkdir(parents=True)
    scheduler_file = folder / "scheduler.json"
    dask = [sys.executable, "-m", "dask"]
    commands = [[*dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", str(scheduler_file)]]
    commands += [
        [*dask, "worker", "--scheduler-file", str(scheduler_file), "--nworkers", "1", "--nthreads", str(THREADS),
         "--no-dashboard", "--local-directory", str(folder / f"worker-{index}"), "--name", f"bench-{index}"]
        for index in range(workers)
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(PROJECT), os.environ.get("PYTHONPATH")]))}
    processes: list[subprocess.Popen] = []
    try:
        for index, command in enumerate(commands):
            with open(folder / f"process-{index}.log", "wb") as log:
                processes.append(subprocess.Popen(command, cwd=PROJECT, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
            if index == 0:
                address = scheduler_address(scheduler_file, processes[0], folder / "process-0.log")
        yield address
    finally:
        for process in processes:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGTERM)
        for process in processes:
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGKILL)
                process.wait()


def scheduler_address(scheduler_file: Path, scheduler: subprocess.Popen, log: Path, timeout: float = 60.0) -> str:
    """The address the scheduler writes to its file once it listens."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and scheduler.poll() is None:
        with contextlib.suppress(OSError, ValueError, KeyError):  # not there yet, or half written
            return json.loads(scheduler_file.read_text())["address"]
        time.sleep(0.1)
    raise RuntimeError(f"dask scheduler did not start: {log.read_text()[-2000:]}")


def connect(address: str, workers: int | None) -> dict:
    """Wait for the cluster's workers, import the stage's code on them, and time a client's
    connection; returns the cluster's size and those times."""
    from distributed import Client

    start = time.perf_counter()
    with Client(address, timeout=60) as client:
        if workers is not None:
            client.wait_for_workers(workers, timeout=120)
        ready = time.perf_counter()
        for module in (RenderStep.__module__, run_stage.__module__):  # what unpickling a task imports
            client.run(importlib.import_module, module)
        imported = time.perf_counter()
        slots = sum(worker["nthreads"] for worker in client.scheduler_info()["workers"].values())
    connect_start = time.perf_counter()
    with Client(address, timeout=60):
        connected = time.perf_counter()
    return {
        "address": address, "slots": slots, "workers_ready_seconds": ready - start,
        "worker_import_seconds": imported - ready, "client_connect_seconds": connected - connect_start,
    }  # fmt: skip


def time_dask(scheduler: str | None, scans: int, folder: Path) -> tuple[dict, dict]:
    """The stage on Dask (the cluster at ``scheduler``, or a local one started here)."""
    with contextlib.ExitStack() as stack:
        start = time.perf_counter()
        address = scheduler or stack.enter_context(local_cluster(WORKERS, folder / "cluster"))
        cluster = connect(address, None if scheduler else WORKERS)
        cluster["started_here"] = scheduler is None
        cluster["start_seconds"] = time.perf_counter() - start  # spawn + workers registered + code imported
        result = time_stage(ExecutorParams(scheduler=address), scans, folder, cluster["slots"])
    connect_share = cluster["client_connect_seconds"] * cluster["slots"] / result["scans"]
    result["overhead_seconds_per_scan_without_connect"] = result["overhead_seconds_per_scan"] - connect_share
    return result, cluster


# Identity training under torchrun ---------------------------------------------------------------
def time_training(processes: int, steps: int, folder: Path) -> dict:
    """``steps`` identity-training steps under ``torchrun --nproc-per-node=processes``."""
    project_copy(folder, TRAINING_INPUTS)
    out = folder / "rank0.json"
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}",
        "-m", "bench.scaleout", "--train-rank", str(folder), "--steps", str(steps), "--out", str(out),
    ]  # fmt: skip
    start = time.perf_counter()
    subprocess.run(command, cwd=PROJECT, check=True)
    result = json.loads(out.read_text())
    result["launch_to_end_seconds"] = time.perf_counter() - start
    result["points_per_second"] = result["points_per_step"] / result["step_seconds_median"]
    return result


def train_rank(root: Path, steps: int, out: Path) -> None:
    """One ``torchrun`` process: ``steps`` identity steps; rank 0 writes the step times."""
    import torch

    from nphm_core.models.config import ModelParams, TrainIdentityParams
    from nphm_core.models.train_identity import train_identity_model
    from nphm_core.models.training import close_distributed, init_distributed

    pin_threads(THREADS)
    raw = load_params_file(PROJECT / "params.yaml")
    model = parse_section(raw, "nphm", ModelParams).identity
    params = parse_section(raw, "train_identity", TrainIdentityParams)
    optimiser = params.optimiser.model_copy(update={"steps": steps, "checkpoint_every": steps, "log_every": steps})
    params = params.model_copy(update={"optimiser": optimiser})
    layout = Layout(root)
    subjects = [record.item_id for record in read_report(layout, "sample_sdf").records if record.ok]
    context = init_distributed("cpu")
    times: list[float] = []
    try:
        train_identity_model(layout, "nphm", model, params, 0, context, subjects, "bench", lambda step: times.append(time.perf_counter()))
    finally:
        close_distributed()
    if context.is_main:
        step_seconds = np.diff(times)  # the first step (warm-up) has no start mark and is left out
        write_json(out, {
            "processes": context.world_size, "threads_per_process": torch.get_num_threads(), "steps": steps,
            "subjects": len(subjects), "batch_subjects": params.batch_subjects,
            "points_per_step": params.batch_subjects * (2 * (params.face_points + params.non_face_points) + params.space_points),
            "step_seconds_median": float(np.median(step_seconds)), "steps_seconds": float(times[-1] - times[0]),
            "network": model.model_dump(mode="json"),
        })  # fmt: skip


# The projection -------------------------------------------------------------------------------
def projection(overhead_per_item: float, per_stage_seconds: float, start_seconds: float) -> dict:
    """Hours for the paper's scans on each of :data:`PROJECTED_WORKERS` from the default run's
    per-item seconds (``metrics/<stage>.json``) plus the measured Dask overheads."""
    project = Layout(PROJECT)
    metrics = {stage: json.loads(project.metrics(stage).read_text()) for stage in PER_SCAN_STAGES + PER_SUBJECT_STAGES}
    seconds = {stage: metrics[stage]["seconds_per_scan"] for stage in PER_SCAN_STAGES}
    seconds |= {stage: metrics[stage]["seconds_per_subject"] for stage in PER_SUBJECT_STAGES}
    items = np.array([PAPER_SCANS] * len(PER_SCAN_STAGES) + [PAPER_SUBJECTS] * len(PER_SUBJECT_STAGES))
    rounds = np.ceil(items / np.array(PROJECTED_WORKERS)[:, None])  # (workers, stages)
    work = np.array(list(seconds.values()))
    overhead = max(overhead_per_item, 0.0)
    hours = ((rounds * (work + overhead)).sum(axis=1) + len(seconds) * per_stage_seconds + start_seconds) / 3600
    bare = (rounds * work).sum(axis=1) / 3600
    return {
        "scans": PAPER_SCANS, "subjects": PAPER_SUBJECTS, "stage_seconds_per_item": seconds,
        "overhead_seconds_per_item": overhead, "per_stage_seconds": per_stage_seconds, "cluster_start_seconds": start_seconds,
        "hours": dict(zip(map(str, PROJECTED_WORKERS), hours.tolist())),
        "hours_without_overhead": dict(zip(map(str, PROJECTED_WORKERS), bare.tolist())),
        "note": "hours(N) = (sum over stages of ceil(items / N) * (seconds_per_item + overhead) + stages * "
        "client_connect + cluster_start + the Dask warm-up run) / 3600, items = 3700 scans (render, landmarks, backproject, rigid_align, "
        "arap_refine) or 255 subjects (flame_fit); seconds_per_item from metrics/*.json of the default run (2 "
        "workers on 2 cores, 60k-vertex scans); overhead: Dask's measured overhead_seconds_per_scan_without_connect "
        "(clamped at 0); the stages run one after the other and each stage's items are spread evenly over N "
        "workers; acquire (the scanner simulation) is left out",
    }  # fmt: skip


def run(scans: int, steps: int, scheduler: str | None, workdir: Path) -> dict:
    import torch

    machine = {
        "cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
        "torch_threads": torch.get_num_threads(), "load_average_at_start": os.getloadavg(),
    }  # fmt: skip
    stage = {
        "in_process": time_stage(ExecutorParams(workers=1), scans, workdir / "in_process", 1),
        "pool": time_stage(ExecutorParams(workers=WORKERS), scans, workdir / "pool", WORKERS),
    }
    stage["dask"], cluster = time_dask(scheduler, scans, workdir / "dask")
    for result in stage.values():
        result["speed_up"] = stage["in_process"]["wall_seconds"] / result["wall_seconds"]
    training = {f"nproc_{n}": time_training(n, steps, workdir / f"train_{n}") for n in (1, WORKERS)}
    training[f"nproc_{WORKERS}"]["speed_up"] = training["nproc_1"]["step_seconds_median"] / training[f"nproc_{WORKERS}"]["step_seconds_median"]
    machine["load_average_at_end"] = os.getloadavg()
    return {
        "benchmark": "scale-out: per-scan stage on a pool and on Dask, identity training under torchrun",
        "stage": "render", "scans": scans, "stage_runs": stage, "cluster": cluster, "training": training,
        "projection": projection(
            stage["dask"]["overhead_seconds_per_scan_without_connect"], cluster["client_connect_seconds"],
            cluster["start_seconds"] + stage["dask"]["warm_up_seconds"],
        ),
        "machine": machine,
        "note": f"render over the same scans through run_stage: in-process, a pool of {WORKERS} and Dask "
        f"({'the cluster at ' + scheduler if scheduler else f'a scheduler and {WORKERS} dask worker processes started here, 1 thread each, with nannies'}); "
        "work_seconds: the sum of the items' own times (ItemRecord.seconds, measured where the item ran); "
        "each mode first runs one scan per slot (warm_up_seconds, the fresh workers' lazy imports) into a root of "
        "its own, then the timed run; overhead_seconds_per_scan = (slots * wall - work) / scans, slot-seconds per scan not spent in the work "
        "(the runner's records and report, pickling, scheduling, the pool's or Dask's start, idle slots at the "
        "end), ..._without_connect less one client connection; cluster start_seconds: processes spawned until every "
        f"worker is registered and has imported the stage's code; training: {steps} steps of the default NPHM "
        "identity network, the same global batch split among the processes, 1 thread each, "
        "step_seconds_median over steps 2.., points_per_second = points of the global batch / median step seconds",
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench/results/scaleout.json"))
    parser.add_argument("--scans", type=int, default=24, help="scans of data/acquire to render in each mode")
    parser.add_argument("--steps", type=int, default=60, help="identity-training steps per torchrun run")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler to use (default: base.executor.scheduler, else start one)")
    parser.add_argument("--workdir", type=Path, default=None, help="folder for the temporary project roots (default: the system's)")
    parser.add_argument("--train-rank", type=Path, default=None, help=argparse.SUPPRESS)  # one torchrun process
    args = parser.parse_args()
    if args.scans < 1 or args.steps < 3:
        parser.error("--scans must be at least 1 and --steps at least 3 (the first step is not timed)")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.train_rank is not None:
        train_rank(args.train_rank, args.steps, args.out)
        return
    project = Layout(PROJECT)
    for stage in ("acquire", "sample_sdf"):  # what the stage runs and the training read
        if not any(record.ok for record in read_report(project, stage).records):
            logger.warning("%s: no items done (run `make repro` first); scale-out benchmark skipped", project.stage_dir(stage))
            return
    pin_threads(THREADS)
    scheduler = args.scheduler or parse_section(load_params_file(PROJECT / "params.yaml"), "base", BaseParams).executor.scheduler
    with tempfile.TemporaryDirectory(prefix="nphm-scaleout-", dir=args.workdir) as workdir:
        results = run(args.scans, args.steps, scheduler, Path(workdir))
    write_json(args.out, results)
    logger.info("render wall seconds: %s", {mode: round(r["wall_seconds"], 2) for mode, r in results["stage_runs"].items()})
    logger.info("training points/s: %s", {n: round(r["points_per_second"]) for n, r in results["training"].items()})
    logger.info("projected hours: %s", {n: round(h, 2) for n, h in results["projection"]["hours"].items()})


if __name__ == "__main__":
    main()
