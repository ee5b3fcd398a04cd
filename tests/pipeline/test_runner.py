import dataclasses
import json
import os
from pathlib import Path

import pytest

from nphm_core.pipeline.atomic import write_json
from nphm_core.pipeline.errors import ScanError, WriteError
from nphm_core.pipeline.layout import Layout, ScanId, SubjectId
from nphm_core.pipeline.params import ExecutorParams
from nphm_core.pipeline.runner import (
    FAILED,
    OK,
    SKIPPED,
    file_digest,
    fingerprint,
    is_timing_key,
    merge_timings,
    read_report,
    run_stage,
    split_timings,
)
from nphm_core.pipeline.threads import THREAD_VARIABLES

ITEMS = [ScanId(f"{i:03d}", "neutral_open") for i in range(6)]


@dataclasses.dataclass(frozen=True)
class Square:
    """Writes a marker per call (to count calls) and fails scans 002 (bad input) and 004 (bug)."""

    calls_dir: Path

    def __call__(self, scan: ScanId) -> dict:
        (self.calls_dir / f"{scan.subject}.{len(list(self.calls_dir.glob(scan.subject + '.*')))}").touch()
        if scan.subject == "002":
            raise ScanError(f"{scan}: scan.ply is empty")
        if scan.subject == "004":
            raise ZeroDivisionError("division by zero\nsecond line")
        return {"square": int(scan.subject) ** 2}


def _calls(path: Path) -> int:
    return len(list(path.iterdir()))


@pytest.mark.parametrize("workers", [1, 2])
def test_failures_are_recorded_and_the_rest_run(tmp_path, workers):
    layout, calls = Layout(tmp_path), tmp_path / "calls"
    calls.mkdir()
    report = run_stage("toy", layout, Square(calls), "fp", ExecutorParams(workers=workers), items=ITEMS)
    status = {r.item: r for r in report.records}
    assert [status[str(s)].status for s in ITEMS] == [OK, OK, FAILED, OK, FAILED, OK]
    assert status["002/neutral_open"].reason == "002/neutral_open: scan.ply is empty"
    assert status["004/neutral_open"].reason == "ZeroDivisionError: division by zero second line"
    assert status["003/neutral_open"].values == {"square": 9}
    on_disk = json.loads(layout.report("toy").read_text())
    assert on_disk["summary"] == {"ok": 4, "failed": 2, "skipped": 0}


def test_rerun_reuses_finished_items_and_retries_failed_ones(tmp_path):
    layout, calls = Layout(tmp_path), tmp_path / "calls"
    calls.mkdir()
    run_stage("toy", layout, Square(calls), "fp", ExecutorParams(workers=1), items=ITEMS)
    assert _calls(calls) == 6
    run_stage("toy", layout, Square(calls), "fp", ExecutorParams(workers=1), items=ITEMS)
    assert _calls(calls) == 8  # only the two failed scans ran again
    run_stage("toy", layout, Square(calls), "other params", ExecutorParams(workers=1), items=ITEMS)
    assert _calls(calls) == 14  # a new fingerprint invalidates everything


@dataclasses.dataclass(frozen=True)
class WriteArtifact:
    """Writes one artifact per scan (atomically) and counts its calls."""

    layout: Layout
    calls_dir: Path

    def __call__(self, scan: ScanId) -> dict:
        (self.calls_dir / f"{scan.subject}.{len(list(self.calls_dir.glob(scan.subject + '.*')))}").touch()
        write_json(self.layout.scan_dir("toy", scan) / "out.json", {"subject": scan.subject})
        return {}


@pytest.mark.parametrize("workers", [1, 2])
def test_an_item_whose_output_is_gone_or_changed_is_computed_again(tmp_path, workers):
    layout, calls = Layout(tmp_path), tmp_path / "calls"
    calls.mkdir()
    work, executor = WriteArtifact(layout, calls), ExecutorParams(workers=workers)
    report = run_stage("toy", layout, work, "fp", executor, items=ITEMS[:3])
    output = report.records[0].outputs["data/toy/000/neutral_open/out.json"]
    assert output["bytes"] == 23 and output["sha256"] == file_digest(layout.scan_dir("toy", ITEMS[0]) / "out.json")
    (layout.scan_dir("toy", ITEMS[0]) / "out.json").unlink()
    (layout.scan_dir("toy", ITEMS[1]) / "out.json").write_text("{}")
    (layout.scan_dir("toy", ITEMS[2]) / "out.json").write_text('{"subject": "00X"}\n')  # same size, other bytes
    touched = layout.scan_dir("toy", ITEMS[3]) / "out.json"
    run_stage("toy", layout, work, "fp", executor, items=ITEMS[:4])
    os.utime(touched)  # touched, content unchanged: reused after comparing the hash
    run_stage("toy", layout, work, "fp", executor, items=ITEMS[:4])
    assert sorted(p.name for p in calls.iterdir()) == ["000.0", "000.1", "001.0", "001.1", "002.0", "002.1", "003.0"]
    assert (layout.scan_dir("toy", ITEMS[0]) / "out.json").exists()


def test_a_killed_run_keeps_finished_records(tmp_path):
    layout, calls = Layout(tmp_path), tmp_path / "calls"
    calls.mkdir()
    run_stage("toy", layout, Square(calls), "fp", ExecutorParams(workers=1), items=ITEMS[:3])
    layout.report("toy").unlink()  # as if killed before the report was written
    run_stage("toy", layout, Square(calls), "fp", ExecutorParams(workers=1), items=ITEMS)
    assert _calls(calls) == 3 + 1 + 3  # 002 retried, 003-005 new, 000-001 reused


def test_downstream_skips_what_upstream_failed(tmp_path):
    layout, calls = Layout(tmp_path), tmp_path / "calls"
    calls.mkdir()
    run_stage("toy", layout, Square(calls), "fp", ExecutorParams(workers=1), items=ITEMS)
    report = run_stage("next", layout, Square(calls), "fp2", ExecutorParams(workers=1), upstream="toy")
    status = {r.item: r for r in report.records}
    assert status["002/neutral_open"].status == SKIPPED
    assert status["002/neutral_open"].reason.startswith("toy: ")
    assert sorted(report.ok_items) == ["000/neutral_open", "001/neutral_open", "003/neutral_open", "005/neutral_open"]
    assert read_report(layout, "next").summary() == {"ok": 4, "failed": 0, "skipped": 2}


def test_upstream_change_invalidates_downstream_reuse(tmp_path):
    layout, calls = Layout(tmp_path), tmp_path / "calls"
    calls.mkdir()
    run_stage("toy", layout, Square(calls), "fp", ExecutorParams(workers=1), items=ITEMS[:2])
    run_stage("next", layout, Square(calls), "fp2", ExecutorParams(workers=1), upstream="toy")
    before = _calls(calls)
    run_stage("next", layout, Square(calls), "fp2", ExecutorParams(workers=1), upstream="toy")
    assert _calls(calls) == before
    run_stage("toy", layout, Square(calls), "fp-new", ExecutorParams(workers=1), items=ITEMS[:2])
    run_stage("next", layout, Square(calls), "fp2", ExecutorParams(workers=1), upstream="toy")
    assert _calls(calls) == before + 4


@dataclasses.dataclass(frozen=True)
class WriteText:
    """Writes ``text`` as each scan's artifact (work whose result depends on no params)."""

    layout: Layout
    text: str

    def __call__(self, scan: ScanId) -> dict:
        write_json(self.layout.scan_dir("toy", scan) / "out.json", {"text": self.text})
        return {}


def test_downstream_counts_the_content_of_what_upstream_wrote(tmp_path):
    """An upstream artifact recomputed to other content reruns the items that read it,
    though the upstream fingerprint is the same; the same content reruns nothing."""
    layout, calls = Layout(tmp_path), tmp_path / "calls"
    calls.mkdir()
    run_stage("toy", layout, WriteText(layout, "a"), "fp", ExecutorParams(workers=1), items=ITEMS[:2])
    run_stage("next", layout, Square(calls), "fp2", ExecutorParams(workers=1), upstream="toy")
    assert _calls(calls) == 2
    (layout.scan_dir("toy", ITEMS[0]) / "out.json").unlink()
    run_stage("toy", layout, WriteText(layout, "a"), "fp", ExecutorParams(workers=1), items=ITEMS[:2])
    run_stage("next", layout, Square(calls), "fp2", ExecutorParams(workers=1), upstream="toy")
    assert _calls(calls) == 2  # recomputed to the same bytes: nothing downstream reruns
    (layout.scan_dir("toy", ITEMS[0]) / "out.json").unlink()
    run_stage("toy", layout, WriteText(layout, "b"), "fp", ExecutorParams(workers=1), items=ITEMS[:2])
    run_stage("next", layout, Square(calls), "fp2", ExecutorParams(workers=1), upstream="toy")
    assert _calls(calls) == 3  # other bytes under the same fingerprint: that item reruns


def test_dask_cluster_runs_items(tmp_path):
    distributed = pytest.importorskip("distributed", reason="dask distributed is part of the environment")
    layout, calls = Layout(tmp_path), tmp_path / "calls"
    calls.mkdir()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        report = run_stage(
            "toy", layout, Square(calls), "fp", ExecutorParams(workers=1, scheduler=cluster.scheduler_address), items=ITEMS
        )
    assert report.summary() == {"ok": 4, "failed": 2, "skipped": 0}
    assert {r.item: r.values for r in report.records}["005/neutral_open"] == {"square": 25}


@dataclasses.dataclass(frozen=True)
class TorchThreads:
    """The thread count torch computes with where the item runs."""

    def __call__(self, scan: ScanId) -> dict:
        import torch

        return {"threads": torch.get_num_threads()}


def test_dask_worker_processes_compute_with_the_stage_thread_count(tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed", reason="dask distributed is part of the environment")
    # Dask's nannies start workers with one thread; a stage pinned to two (what
    # pin_threads(2) leaves in the environment) must get two there, as in its pool.
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        monkeypatch.setenv(THREAD_VARIABLES[0], "2")
        report = run_stage(
            "toy", Layout(tmp_path), TorchThreads(), "fp", ExecutorParams(workers=1, scheduler=cluster.scheduler_address),
            items=ITEMS[:2],
        )  # fmt: skip
    assert [record.values for record in report.records] == [{"threads": 2}, {"threads": 2}]


def test_fingerprint_is_stable_and_sensitive():
    assert fingerprint({"a": 1, "b": [1, 2]}) == fingerprint({"b": [1, 2], "a": 1})
    assert fingerprint({"a": 1}) != fingerprint({"a": 2})


@dataclasses.dataclass(frozen=True)
class FullDiskOn:
    """Writes like WriteText, but the disk is full for one subject."""

    layout: Layout
    subject: str

    def __call__(self, scan: ScanId) -> dict:
        if scan.subject == self.subject:
            raise WriteError(f"{self.layout.scan_dir('toy', scan) / 'out.json'}: cannot write (disk full)")
        write_json(self.layout.scan_dir("toy", scan) / "out.json", {"subject": scan.subject})
        return {}


def test_an_item_that_cannot_be_written_fails_the_stage_after_the_others_are_done(tmp_path):
    layout = Layout(tmp_path)
    with pytest.raises(WriteError, match=r"^1 of 3 items could not be written, the first: .*001/neutral_open/out.json: cannot write \(disk full\)"):
        run_stage("toy", layout, FullDiskOn(layout, "001"), "fp", ExecutorParams(workers=1), items=ITEMS[:3])
    report = read_report(layout, "toy")
    assert [record.ok for record in report.records] == [True, False, True]
    rerun = run_stage("toy", layout, FullDiskOn(layout, "none"), "fp", ExecutorParams(workers=1), items=ITEMS[:3])
    assert all(record.ok for record in rerun.records)


@dataclasses.dataclass(frozen=True)
class TimedWrite:
    """Writes one artifact and returns a result and timings (nested, as evaluate's are)."""

    layout: Layout

    def __call__(self, scan: ScanId) -> dict:
        write_json(self.layout.scan_dir("toy", scan) / "out.json", {"subject": scan.subject})
        return {"square": int(scan.subject) ** 2, "fits": {"nphm": {"chamfer_mm": 1.5, "seconds_per_fit": 0.1 + int(scan.subject)}}}


def _tree_bytes(folder: Path) -> dict[str, bytes]:
    return {str(path.relative_to(folder)): path.read_bytes() for path in sorted(folder.rglob("*")) if path.is_file()}


def test_records_under_data_depend_only_on_the_inputs(tmp_path):
    """Two runs in two roots, at other times, write the same bytes under data/; wall times,
    timing values and file times go to runs/, and read back with the records."""
    trees = []
    for name in ("one", "two"):
        layout = Layout(tmp_path / name)
        report = run_stage("toy", layout, TimedWrite(layout), "fp", ExecutorParams(workers=1), items=ITEMS[:3])
        assert all(record.seconds is not None and record.seconds >= 0 for record in report.records)
        trees.append(_tree_bytes(layout.stage_dir("toy")))
        for scan in ITEMS[:3]:
            text = layout.record("toy", scan).read_text()
            assert "seconds" not in text and "mtime" not in text and str(tmp_path) not in text
        again = read_report(layout, "toy").records[1]
        assert again.values["fits"]["nphm"] == {"chamfer_mm": 1.5, "seconds_per_fit": 1.1}
        assert again.seconds is not None and again.mtime_ns
    assert trees[0] == trees[1] and len(trees[0]) == 7  # 3 artifacts, 3 records, the report


def test_records_without_this_machines_log_still_reuse_their_items(tmp_path):
    """A data/ folder from elsewhere (``dvc pull``, a copied cache) has no runs/: its items
    are reused after their outputs' hashes are checked, and have no wall time."""
    layout, calls = Layout(tmp_path), tmp_path / "calls"
    calls.mkdir()
    run_stage("toy", layout, WriteArtifact(layout, calls), "fp", ExecutorParams(workers=1), items=ITEMS[:2])
    for path in (tmp_path / "runs").rglob("*.json"):
        path.unlink()
    report = run_stage("toy", layout, WriteArtifact(layout, calls), "fp", ExecutorParams(workers=1), items=ITEMS[:2])
    assert _calls(calls) == 2 and report.seconds_per_item() is None


def test_timing_keys_are_split_off_and_merged_back():
    values = {"a": 1, "seconds_per_scan": 2.0, "b": {"points_per_second": 3.0, "c": {"seconds": 4.0, "d": 5}}}
    kept, timings = split_timings(values)
    assert kept == {"a": 1, "b": {"c": {"d": 5}}}
    assert timings == {"seconds_per_scan": 2.0, "b": {"points_per_second": 3.0, "c": {"seconds": 4.0}}}
    assert merge_timings(kept, timings) == values
    assert not is_timing_key("second_moment") and not is_timing_key("chamfer_mm")


@dataclasses.dataclass(frozen=True)
class WriteSubjectScans:
    """A per-subject stage: one artifact per expression of the subject, as ``expressions`` says."""

    layout: Layout
    expressions: dict[str, tuple[str, ...]]

    def __call__(self, subject: SubjectId) -> dict:
        for expression in self.expressions[subject.subject]:
            write_json(self.layout.scan_dir("toy", ScanId(subject.subject, expression)) / "fit.json", {"e": expression})
        return {}


def _files(folder: Path) -> list[str]:
    return sorted(str(path.relative_to(folder)) for path in folder.rglob("*") if path.is_file())


def test_an_item_that_leaves_the_source_leaves_every_output(tmp_path):
    layout, calls = Layout(tmp_path), tmp_path / "calls"
    calls.mkdir()
    (layout.stage_dir("toy") / "notes.txt").parent.mkdir(parents=True)
    (layout.stage_dir("toy") / "notes.txt").write_text("not written by an item")
    work, executor = WriteArtifact(layout, calls), ExecutorParams(workers=1)
    run_stage("toy", layout, work, "fp", executor, items=ITEMS[:3])
    report = run_stage("toy", layout, work, "fp", executor, items=[ITEMS[0], ITEMS[2]])
    assert report.ok_items == [str(ITEMS[0]), str(ITEMS[2])]
    assert _files(layout.stage_dir("toy")) == [
        "000/neutral_open/out.json", "000/neutral_open/record.json",
        "002/neutral_open/out.json", "002/neutral_open/record.json",
        "notes.txt", "report.json",
    ]  # fmt: skip
    assert not (layout.stage_dir("toy") / "001").exists()
    assert not layout.run_log(layout.record("toy", ITEMS[1])).exists()
    assert sorted(p.name for p in calls.iterdir()) == ["000.0", "001.0", "002.0"]


def test_a_subjects_expression_that_leaves_is_removed_when_the_subject_is_computed_again(tmp_path):
    layout, executor = Layout(tmp_path), ExecutorParams(workers=1)
    record_path = lambda subject: layout.subject_record("toy", subject)  # noqa: E731
    subjects = {SubjectId("s1"): "a", SubjectId("s2"): "a"}
    both = WriteSubjectScans(layout, {"s1": ("neutral", "smile"), "s2": ("neutral",)})
    run_stage("toy", layout, both, "fp", executor, items=subjects, record_path=record_path)
    fewer = WriteSubjectScans(layout, {"s1": ("neutral",), "s2": ("neutral",)})
    run_stage("toy", layout, fewer, "fp", executor, items={**subjects, SubjectId("s1"): "b"}, record_path=record_path)
    assert _files(layout.stage_dir("toy")) == [
        "report.json", "s1/neutral/fit.json", "s1/record.json", "s2/neutral/fit.json", "s2/record.json"
    ]
