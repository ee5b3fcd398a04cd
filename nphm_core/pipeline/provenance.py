"""Where a result came from: the code's commit, the params, the machine and its libraries.

Reports and model cards carry it so that a reader can tell two runs' figures apart by
what made them (another commit, other params, another CPU or BLAS, another thread count)
before comparing the figures themselves.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

import threadpoolctl

RESULT_SOURCES = ("nphm_core", "stages", "requirements", "pyproject.toml", "dvc.yaml", "params.yaml")
"""What a result depends on besides the data: the code, the environment's pins, the DAG
and the params (not dvc.lock, metrics/ or reports/, which a run writes)."""


def code_commit(root: Path) -> str | None:
    """The last commit that changed :data:`RESULT_SOURCES`, with ``+changes`` when they
    differ from it in the work tree; None outside git. A commit that adds only a run's
    results names the commit they were computed on, so the result repeats in its clone."""
    try:
        last = subprocess.run(
            ["git", "log", "-1", "--format=%H", "--", *RESULT_SOURCES], cwd=root, capture_output=True, text=True, timeout=30
        )
        if last.returncode != 0 or not last.stdout.strip():
            return None
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", *RESULT_SOURCES],
            cwd=root, capture_output=True, text=True, timeout=30,
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return None
    return last.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def cpu_model() -> str:
    """The CPU's model name as the kernel reports it (``platform.processor()`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def provenance(root: Path, params_path: Path, threads: int) -> dict:
    """The code's commit (:func:`code_commit`), a digest of the params file, and the
    machine: CPU, cores, the thread count the computation ran with, Python, torch, numpy
    and the BLAS libraries loaded."""
    params_path = Path(params_path)
    params = hashlib.sha256(params_path.read_bytes()).hexdigest()[:16] if params_path.is_file() else None
    blas = sorted(
        {f"{pool['internal_api']} {pool.get('version') or ''} {pool.get('architecture') or ''}".strip() for pool in threadpoolctl.threadpool_info()}
    )
    return {
        "commit": code_commit(root),
        "params_sha256": params,
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "threads": threads,
        "python": platform.python_version(),
        "torch": _version("torch"),
        "numpy": _version("numpy"),
        "blas": blas,
    }


def provenance_lines(record: dict) -> list[str]:
    """Markdown lines of a :func:`provenance` record, for a report's last section."""
    return [
        "## Provenance",
        "",
        f"- code: {record['commit'] or 'not a git checkout'}; params.yaml sha256 {record['params_sha256']}",
        f"- machine: {record['cpu']}, {record['cores']} cores, {record['threads']} thread(s) per item",
        f"- python {record['python']}, torch {record['torch']}, numpy {record['numpy']}; BLAS: {', '.join(record['blas'])}",
    ]
