"""Map a function over scans (or subjects), locally or on Dask, recording every failure.

A stage hands :func:`run_stage` its items, a picklable work function and a fingerprint
of what the result depends on. Each item's outcome is written to its own record file the
moment it finishes, so a killed or stopped run keeps everything already done, and a rerun
with the same fingerprint reuses those results instead of recomputing them. A work
function that raises fails only its own item; the reason is one line in the stage report.
One run at a time holds a stage's folder: a second one stops at once.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import logging
import os
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from nphm_core.pipeline.atomic import recording_writes, remove_leftovers, write_json
from nphm_core.pipeline.errors import ScanError, WriteError, one_line
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.pipeline.params import ExecutorParams, Section
from nphm_core.pipeline.process import hold_folder, start_pool_worker
from nphm_core.pipeline.threads import pin_threads, pinned_threads

logger = logging.getLogger(__name__)

OK = "ok"
FAILED = "failed"
SKIPPED = "skipped"

CANNOT_WRITE = "cannot_write"
"""Set in the values of an item that failed because an artifact could not be written (disk
full, permission): a fault of the machine, not of the item, so the stage does not end as
done (:func:`run_stage` raises once every other item has run)."""

REASON_CHARS = 500
"""The longest failure reason a report keeps of an error message."""


TIMING_SUFFIXES = ("seconds", "per_second")
"""A value whose key ends so (``seconds``, ``seconds_per_fit``, ``points_per_second``;
``seconds_per_scan`` too) is a timing: what the machine took, not what the inputs
determine. Records keep timings apart from the results (:class:`ItemRecord`), and the
reproducibility check does not compare them."""


def is_timing_key(key: str) -> bool:
    return key == "seconds" or key.startswith("seconds_") or key.endswith(TIMING_SUFFIXES)


def split_timings(values: Any) -> tuple[Any, dict]:
    """``values`` without its timing keys (at any depth), and those keys alone, nested as
    they were (``{}`` where there are none)."""
    if not isinstance(values, dict):
        return values, {}
    kept, timings = {}, {}
    for key, value in values.items():
        if is_timing_key(key):
            timings[key] = value
            continue
        kept[key], inner = split_timings(value)
        if inner:
            timings[key] = inner
    return kept, timings


def merge_timings(values: Any, timings: dict) -> Any:
    """The inverse of :func:`split_timings`."""
    if not isinstance(values, dict) or not timings:
        return values
    merged = dict(values)
    for key, value in timings.items():
        merged[key] = merge_timings(merged[key], value) if key in merged and isinstance(value, dict) else value
    return merged


@dataclasses.dataclass
class ItemRecord:
    """Outcome of one item of one stage.

    Its results (:meth:`to_json`: status, values, fingerprint, outputs) are written inside
    the stage's DVC output and depend only on the inputs; what this machine measured
    (:meth:`run_json`: wall time, timing values, file modification times) is written apart,
    under ``runs/`` (:meth:`~nphm_core.pipeline.layout.Layout.run_log`), so that equal results
    are equal bytes, and equal DVC hashes, on every run and in every clone.

    Attributes:
        item: ``subject/expression`` (or ``subject`` for per-subject stages).
        status: ``ok``, ``failed`` or ``skipped`` (an upstream stage failed it).
        reason: one line saying why it failed or was skipped; empty when ok.
        seconds: wall time of the work function; None where this machine has no log of it.
        values: key numbers the work function returned (JSON types), timings included.
        fingerprint: what the result depends on; a rerun with the same one reuses it.
        outputs: the artifacts the work wrote (path relative to the project root ->
            ``bytes`` and ``sha256``); a rerun reuses the item only while every one of them
            is there with its recorded content, and the items downstream count their content.
        mtime_ns: each output's modification time when it was recorded (a file untouched
            since is not read again to check its content).
    """

    item: str
    status: str
    reason: str = ""
    seconds: float | None = None
    values: dict[str, Any] = dataclasses.field(default_factory=dict)
    fingerprint: str = ""
    outputs: dict[str, dict] = dataclasses.field(default_factory=dict)
    mtime_ns: dict[str, int] = dataclasses.field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == OK

    @property
    def item_id(self) -> ScanId | SubjectId:
        """The item as an id: ``subject/expression`` or ``subject``."""
        return ScanId.parse(self.item) if "/" in self.item else SubjectId(self.item)

    def to_json(self) -> dict:
        """What the inputs determine: everything but the timings and modification times."""
        values, _ = split_timings(self.values)
        return {
            "item": self.item, "status": self.status, "reason": self.reason, "values": values,
            "fingerprint": self.fingerprint, "outputs": self.outputs,
        }  # fmt: skip

    def run_json(self) -> dict:
        """What this machine measured: wall time, timing values, modification times."""
        return {"seconds": self.seconds, "timings": split_timings(self.values)[1], "mtime_ns": self.mtime_ns}

    @classmethod
    def from_json(cls, data: dict, run: dict | None = None) -> ItemRecord:
        """A record from its :meth:`to_json` and (where this machine has it) :meth:`run_json`."""
        run = run or {}
        return cls(
            item=data["item"], status=data["status"], reason=data.get("reason", ""),
            seconds=run.get("seconds"), values=merge_timings(data.get("values", {}), run.get("timings", {})),
            fingerprint=data.get("fingerprint", ""),
            outputs={path: {"bytes": o["bytes"], "sha256": o["sha256"]} for path, o in data.get("outputs", {}).items()},
            mtime_ns=dict(run.get("mtime_ns", {})),
        )  # fmt: skip


def describe_output(path: Path) -> dict:
    """What a record keeps of one artifact: ``bytes`` and ``sha256`` (hex, 16)."""
    return {"bytes": path.stat().st_size, "sha256": file_digest(path)}


def file_digest(path: Path) -> str:
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()[:16]


def result_fingerprint(record: ItemRecord) -> str:
    """An item's result as the items downstream see it: what it was computed from and the
    content of every artifact it wrote."""
    return fingerprint(record.fingerprint, sorted((path, output["sha256"]) for path, output in record.outputs.items()))


@dataclasses.dataclass
class StageReport:
    stage: str
    records: list[ItemRecord]

    @property
    def ok_items(self) -> list[str]:
        return [record.item for record in self.records if record.ok]

    def summary(self) -> dict[str, int]:
        counts = {OK: 0, FAILED: 0, SKIPPED: 0}
        for record in self.records:
            counts[record.status] += 1
        return counts

    def seconds_per_item(self) -> float | None:
        """Mean wall time of the finished items this machine has a time for."""
        times = [record.seconds for record in self.records if record.ok and record.seconds is not None]
        return sum(times) / len(times) if times else None

    def to_json(self) -> dict:
        return {"stage": self.stage, "summary": self.summary(), "items": [record.to_json() for record in self.records]}

    def run_json(self) -> dict:
        return {record.item: record.run_json() for record in self.records}


def fingerprint(*parts: Any) -> str:
    """Short stable hash of JSON-able parts; a params section counts by the values that change
    a result (:meth:`~nphm_core.pipeline.params.Section.result_dump`)."""
    normalised = [part.result_dump() if isinstance(part, Section) else part for part in parts]
    payload = json.dumps(normalised, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def read_record(layout: Layout, path: Path) -> ItemRecord | None:
    """The record at ``path`` with this machine's log of it; None where it is missing or
    damaged (the item is then computed again)."""
    data, run = _read_json(path), _read_json(layout.run_log(path))
    try:
        return ItemRecord.from_json(data, run if isinstance(run, dict) else None)
    except (TypeError, KeyError, AttributeError):
        return None


def write_record(layout: Layout, path: Path, record: ItemRecord) -> None:
    write_json(path, record.to_json())
    write_json(layout.run_log(path), record.run_json())


def read_report(layout: Layout, stage: str) -> StageReport:
    """The report an earlier run of ``stage`` wrote, with this machine's times where it has
    them; a missing report reads as empty."""
    path = layout.report(stage)
    if not path.exists():
        return StageReport(stage, [])
    data = json.loads(path.read_text())
    runs = _read_json(layout.run_log(path))
    runs = runs if isinstance(runs, dict) else {}
    return StageReport(stage, [ItemRecord.from_json(item, runs.get(item["item"])) for item in data["items"]])


def write_report(layout: Layout, report: StageReport) -> None:
    write_json(layout.report(report.stage), report.to_json())
    write_json(layout.run_log(layout.report(report.stage)), report.run_json())


def upstream_items(layout: Layout, upstream: str) -> tuple[dict[ScanId, str], list[ItemRecord]]:
    """Scans an upstream stage finished (with their fingerprints), and skip records for the rest."""
    report = read_report(layout, upstream)
    ready, skipped = {}, []
    for record in report.records:
        if record.ok:
            ready[ScanId.parse(record.item)] = result_fingerprint(record)
        else:
            # The stage that failed it stays named, however far downstream the skip goes.
            reason = record.reason if record.status == SKIPPED else f"{upstream}: {record.reason}"
            skipped.append(ItemRecord(record.item, SKIPPED, reason=reason))
    return ready, skipped


@dataclasses.dataclass
class SubjectScans:
    """What a per-scan stage finished, grouped by subject (for per-subject stages after it).

    subjects: every subject the stage saw (ok or not); expressions: each subject's
    finished expressions; fingerprint: one hash of each subject's finished results.
    """

    stage: str
    subjects: list[SubjectId]
    expressions: dict[str, list[str]]
    fingerprint: dict[str, str]

    def items(self, subjects: list[SubjectId]) -> tuple[dict[SubjectId, str], list[ItemRecord]]:
        """Run items (subject -> upstream fingerprint) among ``subjects``, and skip records
        for those with no finished scan."""
        ready = {s: self.fingerprint[s.subject] for s in subjects if s.subject in self.expressions}
        skipped = [
            ItemRecord(s.subject, SKIPPED, reason=f"{self.stage}: no finished scan")
            for s in subjects
            if s.subject not in self.expressions
        ]
        return ready, skipped


def scans_by_subject(layout: Layout, stage: str) -> SubjectScans:
    records = read_report(layout, stage).records
    # A failed item's name may be a placeholder (``subject/-``): take only its subject.
    subjects = sorted({SubjectId(record.item.split("/")[0]) for record in records})
    expressions: dict[str, list[str]] = {}
    upstream: dict[str, list[str]] = {}
    for record in records:
        if record.ok:
            expressions.setdefault(record.item_id.subject, []).append(record.item_id.expression)
            upstream.setdefault(record.item_id.subject, []).append(result_fingerprint(record))
    return SubjectScans(stage, subjects, expressions, {s: fingerprint(sorted(f)) for s, f in upstream.items()})


def _run_one(work: Callable[[Any], dict | None], item: Any, item_fingerprint: str) -> ItemRecord:
    start = time.perf_counter()
    with recording_writes() as written:
        try:
            values = work(item) or {}
            status, reason = OK, ""
        except ScanError as error:
            values, status, reason = {}, FAILED, one_line(error, REASON_CHARS)
        except WriteError as error:
            values, status, reason = {CANNOT_WRITE: True}, FAILED, one_line(error, REASON_CHARS)
        except Exception as error:  # noqa: BLE001 - one bad item must not stop thousands; logged with traceback
            logger.debug("item %s failed:\n%s", item, traceback.format_exc())
            values, status, reason = {}, FAILED, one_line(f"{type(error).__name__}: {error}")
    paths = [path for path in dict.fromkeys(written) if path.exists()]
    outputs = {str(path): describe_output(path) for path in paths}
    mtimes = {str(path): path.stat().st_mtime_ns for path in paths}
    return ItemRecord(str(item), status, reason, time.perf_counter() - start, values, item_fingerprint, outputs, mtimes)


def _run_pinned(work: Callable[[Any], dict | None], item: Any, item_fingerprint: str, threads: int | None) -> ItemRecord:
    """:func:`_run_one` with the stage's thread count pinned first (None: as the worker is)."""
    if threads is not None:
        pin_threads(threads)
    return _run_one(work, item, item_fingerprint)


def _portable(layout: Layout, record: ItemRecord) -> ItemRecord:
    """``record`` with paths relative to the project root (outputs, and a reason naming a
    file of the project), so that two clones write the same record."""
    outputs = {os.path.relpath(path, layout.root): output for path, output in record.outputs.items()}
    mtimes = {os.path.relpath(path, layout.root): mtime for path, mtime in record.mtime_ns.items()}
    reason = record.reason.replace(f"{layout.root}{os.sep}", "")
    return dataclasses.replace(record, outputs=outputs, mtime_ns=mtimes, reason=reason)


def _missing_output(layout: Layout, record: ItemRecord) -> str | None:
    """The first recorded output of ``record`` that is gone or has other content, or None.

    Size first, then the modification time: only a file touched since it was written is
    read again to compare its hash (as DVC does), so a rerun over thousands of untouched
    items reads none of them.
    """
    for relative, output in record.outputs.items():
        path = layout.root / relative
        if not isinstance(output, dict) or not path.is_file():
            return relative
        stat = path.stat()
        if stat.st_size != output["bytes"]:
            return relative
        if stat.st_mtime_ns != record.mtime_ns.get(relative) and file_digest(path) != output["sha256"]:
            return relative
    return None


def run_stage(
    stage: str,
    layout: Layout,
    work: Callable[[ScanId], dict | None],
    stage_fingerprint: str,
    executor: ExecutorParams,
    *,
    upstream: str | None = None,
    items: Sequence[ScanId] | Mapping[ScanId, str] = (),
    skipped: Iterable[ItemRecord] = (),
    record_path: Callable[[ScanId], Path] | None = None,
) -> StageReport:
    """Run ``work`` on every item not already done with the same fingerprint; write the report.

    Args:
        stage: stage name (report and record locations).
        layout: artifact layout.
        work: picklable callable; returns key numbers or raises (ScanError for bad input).
        stage_fingerprint: hash of the params and code the result depends on.
        executor: ``workers`` for a local pool, or a Dask ``scheduler`` address.
        upstream: take the items an upstream stage finished (and skip those it failed);
            an item's fingerprint then also covers its upstream result.
        items: the items to produce when there is no upstream stage; a mapping gives each
            item a fingerprint of its inputs, combined with ``stage_fingerprint``.
        skipped: records of items that failed before reaching this stage.
        record_path: where an item's record lives (default: the per-scan record).

    Raises:
        WriteError: some item's artifact could not be written (after every item has run
            and the report is written; the rerun retries only those).
        FolderBusy: another run of the stage is writing its folder.
    """
    with hold_folder(layout.stage_dir(stage)):
        left = remove_leftovers(layout.stage_dir(stage))
        if left:
            logger.info("%s: removed %d temporary files a stopped run left", stage, left)
        return _run_stage(stage, layout, work, stage_fingerprint, executor, upstream, items, skipped, record_path)


def _run_stage(
    stage: str,
    layout: Layout,
    work: Callable[[ScanId], dict | None],
    stage_fingerprint: str,
    executor: ExecutorParams,
    upstream: str | None,
    items: Sequence[ScanId] | Mapping[ScanId, str],
    skipped: Iterable[ItemRecord],
    record_path: Callable[[ScanId], Path] | None,
) -> StageReport:
    record_path = record_path or (lambda item: layout.record(stage, item))
    if isinstance(items, Mapping):
        wanted = {item: fingerprint(stage_fingerprint, item_fp) for item, item_fp in items.items()}
    else:
        wanted = {item: stage_fingerprint for item in items}
    skipped = list(skipped)
    if upstream is not None:
        ready, upstream_skipped = upstream_items(layout, upstream)
        wanted.update({item: fingerprint(stage_fingerprint, upstream_fp) for item, upstream_fp in ready.items()})
        skipped += upstream_skipped
    previous_report = read_report(layout, stage)
    done: dict[str, ItemRecord] = {}
    todo: list[tuple[ScanId, str]] = []
    for item, item_fingerprint in wanted.items():
        previous = read_record(layout, record_path(item))
        reusable = previous is not None and previous.ok and previous.fingerprint == item_fingerprint
        missing = _missing_output(layout, previous) if reusable else None
        if missing is not None:
            logger.info("%s: %s: output %s is gone or changed; computing the item again", stage, item, missing)
        if reusable and missing is None:
            done[str(item)] = previous
        else:
            todo.append((item, item_fingerprint))
    if done:
        logger.info("%s: reusing %d finished items, running %d", stage, len(done), len(todo))

    def finish(record: ItemRecord, item: ScanId) -> None:
        record = _portable(layout, record)
        write_record(layout, record_path(item), record)
        if not record.ok:
            logger.warning("%s: %s failed: %s", stage, record.item, record.reason)
        done[record.item] = record

    _dispatch(stage, todo, work, executor, finish)
    ordered = [done[str(item)] for item in wanted] + skipped
    report = StageReport(stage, sorted(ordered, key=lambda record: record.item))
    write_report(layout, report)
    _remove_stale(layout, previous_report, report, [record_path(item) for item in wanted], record_path)
    unwritten = [record for record in report.records if not record.ok and record.values.get(CANNOT_WRITE)]
    if unwritten:
        raise WriteError(
            f"{len(unwritten)} of {len(report.records)} items could not be written, the first: {unwritten[0].reason} "
            f"(the other items are kept; free space or fix permissions and rerun)"
        )
    return report


def _remove_stale(
    layout: Layout, previous: StageReport, current: StageReport, current_records: list[Path], record_path: Callable
) -> None:
    """Delete what the last run of the stage wrote and this one no longer has: the outputs
    and records of items that left the source, and outputs a recomputed item did not write
    again (a subject's expression that was removed). Only files a record names are touched,
    so a stage's folder keeps nothing that a metric or a later stage could read by mistake
    and its DVC hash covers the current items alone."""
    kept = {layout.root / path for record in current.records for path in record.outputs} | set(current_records)
    stale = {layout.root / path for record in previous.records for path in record.outputs}
    for record in previous.records:
        try:
            stale.add(record_path(record.item_id))
        except ValueError:  # a placeholder name of an item that failed before it had one: no record file
            continue
    root = layout.root.resolve()
    data = (layout.root / "data").resolve()
    removed = 0
    for path in sorted(stale - kept):
        if not path.is_file() or path.is_symlink():
            continue
        real = path.resolve()
        if not real.is_relative_to(root):
            continue
        path.unlink()
        removed += 1
        if real.is_relative_to(data):
            layout.run_log(path).unlink(missing_ok=True)
        for folder in path.parents:
            if folder == layout.root or not folder.is_relative_to(layout.root) or any(folder.iterdir()):
                break
            folder.rmdir()
    if removed:
        logger.info("%s: removed %d files of items that are no longer in it", current.stage, removed)


Todo = list[tuple[ScanId, str]]


def _dispatch(stage: str, todo: Todo, work: Callable, executor: ExecutorParams, finish: Callable) -> None:
    if not todo:
        return
    progress = tqdm(total=len(todo), desc=stage, unit="item", dynamic_ncols=True)
    try:
        if executor.scheduler:
            _dispatch_dask(todo, work, executor.scheduler, finish, progress)
        elif executor.workers == 1 or len(todo) == 1:
            for item, item_fingerprint in todo:
                finish(_run_one(work, item, item_fingerprint), item)
                progress.update()
        else:
            _dispatch_pool(todo, work, executor.workers, finish, progress)
    finally:
        progress.close()


def _dispatch_pool(todo: Todo, work: Callable, workers: int, finish: Callable, progress: tqdm) -> None:
    """Local process pool; a crashed worker (segfault, OOM kill) fails only unfinished items."""
    pending = list(todo)
    for attempt in range(2):
        pool = concurrent.futures.ProcessPoolExecutor(max_workers=min(workers, len(pending)), initializer=start_pool_worker)
        try:
            futures = {pool.submit(_run_one, work, item, item_fp): (item, item_fp) for item, item_fp in pending}
            crashed = []
            for future in concurrent.futures.as_completed(futures):
                try:
                    finish(future.result(), futures[future][0])
                    progress.update()
                except concurrent.futures.process.BrokenProcessPool:
                    crashed.append(futures[future])
        except BaseException:
            # Stopped or interrupted: no new item starts, and the caller does not wait for the
            # running ones (the workers end with this process).
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
        if not crashed:
            return
        pending = crashed
        logger.warning("a worker process died; retrying %d unfinished items (attempt %d)", len(pending), attempt + 2)
    for item, _ in pending:
        finish(ItemRecord(str(item), FAILED, "worker process died (crash or out of memory)"), item)
        progress.update()


def _dispatch_dask(todo: Todo, work: Callable, address: str, finish: Callable, progress: tqdm) -> None:
    from distributed import Client, as_completed

    # Dask's workers did not start from this process: each item pins the stage's thread
    # count itself, as pool workers inherit it (a result repeats to the bit only for one count).
    threads = pinned_threads()
    with Client(address) as client:
        items = [item for item, _ in todo]
        futures = client.map(
            _run_pinned, [work] * len(todo), items, [fp for _, fp in todo], [threads] * len(todo), pure=False
        )
        by_key = {future.key: item for future, item in zip(futures, items)}
        for future in as_completed(futures):
            item = by_key[future.key]
            try:
                record = future.result()
            except Exception as error:  # noqa: BLE001 - a lost worker fails its item, not the stage
                record = ItemRecord(str(item), FAILED, one_line(f"dask: {type(error).__name__}: {error}"))
            finish(record, item)
            progress.update()
