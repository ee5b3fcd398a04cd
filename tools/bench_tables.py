"""Render the tables of ``docs/benchmarks.md`` from ``bench/results/*.json``, so that no
benchmark figure is typed by hand (issue 22).

Each generated table sits between two marker comments, which this tool keeps, replacing
what lies between them::

    <!-- bench-table: frontend -->
    | ... |
    <!-- /bench-table -->

    python tools/bench_tables.py           # rewrite the doc's tables in place (atomically)
    python tools/bench_tables.py --check   # exit 1, one line per table out of date; 0 when none is

``make bench`` runs it last. A result file or key a table needs that is missing gives one
line naming the file and the key, and exit 2. The prose between the tables is not touched.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nphm_core.pipeline.atomic import atomic_path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
DOC = ROOT / "docs" / "benchmarks.md"

_BLOCK = re.compile(r"(?P<open><!-- bench-table: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(?P<close><!-- /bench-table -->)", re.DOTALL)


class TableError(Exception):
    """A result file or key that a table needs is missing or unreadable (one line naming both)."""


class Results:
    """The JSON files of a results folder, each read once; :meth:`get` names the file and the
    key path of anything missing."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self._read: dict[str, dict] = {}

    def _shown(self, name: str) -> str:
        return shown(self.folder / name)

    def get(self, name: str, *keys: str) -> Any:
        """``name``'s value at ``keys`` (``get("marching.json", "resolution")``)."""
        if name not in self._read:
            path = self.folder / name
            if not path.is_file():
                raise TableError(f"{self._shown(name)}: no such file (key {'.'.join(keys)}); run `make bench`")
            try:
                self._read[name] = json.loads(path.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
                raise TableError(f"{self._shown(name)}: not readable as JSON ({error})") from None
        value: Any = self._read[name]
        for depth, key in enumerate(keys):
            if isinstance(value, list) and key.isdigit() and int(key) < len(value):
                value = value[int(key)]  # a list's item by its index (``get("x.json", "points", "0")``)
                continue
            if not isinstance(value, dict) or key not in value:
                raise TableError(f"{self._shown(name)}: no key {'.'.join(keys[: depth + 1])}")
            value = value[key]
        return value

    def number(self, name: str, *keys: str) -> float:
        """:meth:`get` of a figure, which must be a number (null: the benchmark did not measure it)."""
        value = self.get(name, *keys)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TableError(f"{self._shown(name)}: key {'.'.join(keys)} is {json.dumps(value)}, not a number")
        return float(value)


def row(*cells: str) -> str:
    """One markdown table row; an empty cell is written ``| |``."""
    return "|" + "|".join(f" {cell} " if cell else " " for cell in cells) + "|"


def header(*cells: str) -> list[str]:
    return [row(*cells), "|" + "---|" * len(cells)]


def fixed(value: float, decimals: int = 2) -> str:
    """``1.2522`` -> ``1.25`` (seconds, mm, deg)."""
    return f"{value:.{decimals}f}"


def count(value: float) -> str:
    """``1577668`` -> ``1,577,668``."""
    return f"{value:,.0f}"


def scientific(value: float) -> str:
    """``9.83e-06`` -> ``9.8e-6``."""
    mantissa, exponent = f"{value:.1e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def per_scan(cells: list[str]) -> str:
    """One cell for every scan of a case: ``a`` when all scans give ``a``, else ``a, b``."""
    return cells[0] if len(set(cells)) == 1 else ", ".join(cells)


def shown(path: Path) -> str:
    """``path`` relative to the project where it lies inside it."""
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def frontend(results: Results) -> list[str]:
    """Seconds per front-half stage, current and previous path (``frontend.json``, the
    synthetic scans, and ``frontend_ict.json``, the ICT ones): ``seconds_per_scan.{render,
    landmarks, backproject, rigid_align, previous_render, previous_backproject, acquire}``,
    ``front_half_seconds_per_scan``, ``previous_front_half_seconds_per_scan``,
    ``machine.cpus`` and ``scan_vertices_mean`` (ICT). The previous path has the same
    landmarks and rigid_align steps (``bench.frontend``)."""
    files = ("frontend.json", "frontend_ict.json")
    cpus = sorted({int(results.number(name, "machine", "cpus")) for name in files})
    ict_vertices = results.number("frontend_ict.json", "scan_vertices_mean") / 1e6

    def both(label: str, current: str, previous: str | None, decimals: int = 2, bold: bool = False, otherwise: str = "") -> str:
        """``current`` and ``previous`` (dotted keys; None: ``otherwise`` in its place) of each file."""
        cells = [label]
        for name in files:
            cells.append(fixed(results.number(name, *current.split(".")), decimals))
            cells.append(fixed(results.number(name, *previous.split(".")), decimals) if previous else otherwise)
        return row(*(f"**{cell}**" if bold and cell else cell for cell in cells))

    return [
        *header(
            f"seconds per scan ({' and '.join(map(str, cpus))} cores)", "synthetic, current", "synthetic, previous path",
            f"ICT ({ict_vertices:.2f}M vertices), current", "ICT, previous path",
        ),  # fmt: skip
        both("render (whole stage step)", "seconds_per_scan.render", "seconds_per_scan.previous_render"),
        both("landmarks (MediaPipe)", "seconds_per_scan.landmarks", "seconds_per_scan.landmarks"),
        both("backproject", "seconds_per_scan.backproject", "seconds_per_scan.previous_backproject"),
        both("rigid_align", "seconds_per_scan.rigid_align", None, otherwise="(current step)"),
        both(
            "front half (render + landmarks + backproject + rigid_align)", "front_half_seconds_per_scan",
            "previous_front_half_seconds_per_scan", bold=True,
        ),  # fmt: skip
        both("acquire (simulating the scan, for information)", "seconds_per_scan.acquire", None, decimals=1),
    ]


def registration(results: Results) -> list[str]:
    """``registration.json``: ``flame_fit_seconds_per_subject``, ``flame_fit_scans``,
    ``arap_refine_seconds_per_scan``, ``registration_vertices``,
    ``registration_face_vertices`` and ``targets.{flame_fit_seconds_per_subject,
    arap_refine_seconds_per_scan}``."""
    name = "registration.json"
    return [
        *header("", "seconds", "target"),
        row(
            f"flame_fit, one subject of {count(results.number(name, 'flame_fit_scans'))} scans",
            fixed(results.number(name, "flame_fit_seconds_per_subject"), 1),
            f"{results.number(name, 'targets', 'flame_fit_seconds_per_subject'):g}",
        ),
        row(
            f"arap_refine, per scan ({count(results.number(name, 'registration_vertices'))}-vertex registration, "
            f"{count(results.number(name, 'registration_face_vertices'))} on the face)",
            fixed(results.number(name, "arap_refine_seconds_per_scan"), 1),
            f"{results.number(name, 'targets', 'arap_refine_seconds_per_scan'):g}",
        ),
    ]


def model(results: Results) -> list[str]:
    """``identity_network.json``: ``anchors``, ``symmetric``, ``config.{layers, hidden}`` and,
    of ``results.trained_like``, ``code_std``, ``points_per_second.{sparse, sparse_autograd, dense}``,
    ``speedup``, ``speedup_over_sparse_autograd``, ``mean_active_members_per_point``, ``max_abs_sdf_difference`` and
    ``max_abs_sdf_difference_mm`` (members: the K anchors and the global one);
    ``marching.json``: ``resolution``, ``evaluations_coarse_to_fine``, ``evaluations_dense``,
    ``evaluation_ratio`` and ``meshes_identical`` (else ``max_vertex_difference``)."""
    network, trained = "identity_network.json", ("results", "trained_like")
    anchors = int(results.number(network, "anchors"))
    symmetric = " symmetric" if results.get(network, "symmetric") else ""
    size = f"{int(results.number(network, 'config', 'layers'))} x {int(results.number(network, 'config', 'hidden'))}"
    code_std = results.number(network, *trained, "code_std")
    members = fixed(results.number(network, *trained, "mean_active_members_per_point"), 1)
    difference = results.number(network, *trained, "max_abs_sdf_difference")
    difference_mm = results.number(network, *trained, "max_abs_sdf_difference_mm")
    marching = "marching.json"
    same = results.get(marching, "meshes_identical")
    mesh = "identical mesh" if same else f"max vertex difference {results.number(marching, 'max_vertex_difference'):.2g}"
    return [
        *header("", "sparse / coarse-to-fine", "dense", "ratio"),
        row(
            f"identity network at the paper's size (K = {anchors}{symmetric}, {size}), forward + backward of an eikonal"
            f" loss, points/s (codes ~N(0, {code_std:g})); sparse: the explicit gradient",
            count(results.number(network, *trained, "points_per_second", "sparse")),
            count(results.number(network, *trained, "points_per_second", "dense")),
            f"{fixed(results.number(network, *trained, 'speedup'), 1)}x ({members} of {anchors + 1} members per point;"
            f" max SDF difference {scientific(difference)} units = {difference_mm:.2g} mm)",
        ),
        row(
            "the same, sparse with autograd's double backward (the previous path), points/s",
            count(results.number(network, *trained, "points_per_second", "sparse_autograd")),
            "",
            f"explicit {fixed(results.number(network, *trained, 'speedup_over_sparse_autograd'), 2)}x faster",
        ),
        row(
            f"marching cubes at {int(results.number(marching, 'resolution'))}^3 of a head SDF, evaluations",
            count(results.number(marching, "evaluations_coarse_to_fine")),
            count(results.number(marching, "evaluations_dense")),
            f"{fixed(results.number(marching, 'evaluation_ratio'), 1)}x fewer, {mesh}",
        ),
    ]


SOURCE_LABELS = {"synthetic": "synthetic", "ict": "ICT"}
SPREAD_COLUMNS = (
    "back-projection mm (as detected)", "rigid rotation deg (landmark frame)", "canonical frame rotation deg",
    "FLAME correspondence mm", "ARAP correspondence mm",
)  # fmt: skip
"""The identity-spread tables' columns after the first."""


def identity_spread(results: Results) -> list[str]:
    """``identity_spread.json``: per source and spread (in identity standard deviations) of
    ``median_over_seeds``, ``backproject_mm`` (the template's convention), in brackets
    ``backproject_detected_mm``, then ``rotation_deg``, ``canonical_rotation_deg``,
    ``flame_correspondence_mm`` and ``arap_correspondence_mm``."""
    name = "identity_spread.json"
    sources = results.get(name, "median_over_seeds")
    lines = header("source, spread (sd)", *SPREAD_COLUMNS)
    for source in sources:
        spreads = sorted(results.get(name, "median_over_seeds", source), key=float)

        def figures(key: str) -> str:
            return " / ".join(fixed(results.number(name, "median_over_seeds", source, spread, key)) for spread in spreads)

        lines.append(
            row(
                f"{SOURCE_LABELS.get(source, source)} {' / '.join(spreads)}",
                f"{figures('backproject_mm')} ({figures('backproject_detected_mm')})",
                figures("rotation_deg"),
                figures("canonical_rotation_deg"),
                figures("flame_correspondence_mm"),
                figures("arap_correspondence_mm"),
            )
        )
    return lines


SPREAD_FIGURES = ("rotation_deg", "canonical_rotation_deg", "flame_correspondence_mm", "arap_correspondence_mm")
"""The figures after the back-projection in an identity-spread table's row, in its column order."""


def identity_spread_held_out(results: Results) -> list[str]:
    """``identity_spread_held_out.json`` (``--role held_out``): ICT at 2 sd on seeds the
    params were not chosen on, a row per seed, then the median over them and whether each
    bar is met (``bars_met``), in :func:`identity_spread`'s columns."""
    name = "identity_spread_held_out.json"
    if results.get(name, "role") != "held_out":
        raise TableError(f"{shown(results.folder / name)}: key role is not \"held_out\"")
    lines = header("ICT at 2 sd, held-out seed", *SPREAD_COLUMNS)

    def cells(*keys: str) -> list[str]:
        def figure(key: str) -> str:
            return fixed(results.number(name, *keys, key))

        return [f"{figure('backproject_mm')} ({figure('backproject_detected_mm')})", *(figure(key) for key in SPREAD_FIGURES)]

    def bar(key: str) -> str:
        met = results.get(name, "bars_met", key)
        return f"<= {results.number(name, 'bars_at_2x_on_ict', key):g}: {'met' if met else 'not met'}"

    points = results.get(name, "points")
    at_2x = [str(i) for i, point in enumerate(points) if point.get("source") == "ict" and point.get("spread") == 2.0]
    for index in sorted(at_2x, key=lambda index: results.number(name, "points", index, "seed")):
        lines.append(row(f"{results.number(name, 'points', index, 'seed'):g}", *cells("points", index)))
    lines.append(row(f"median over {len(at_2x)} seeds", *cells("median_over_seeds", "ict", "2")))
    lines.append(row("bar", f"{bar('backproject_mm')} ({bar('backproject_detected_mm')})", *(bar(key) for key in SPREAD_FIGURES)))
    return lines


CASE_LABELS = {
    "as_scanned": "as scanned",
    "turned_70deg": "turned 70 deg",
    "turned_between_axes": "turned 45 and 30 deg, between the axes",
    "z_up_face_to_minus_y": "z up, face towards -y",
    "metres": "metres",
    "no_colours": "no colours",
    "false_colours": "false colours (from the normals)",
    "in_a_room": "a floor 1.3 m below and a ball 1.2 m away",
    "loose_vertices": "5000 loose vertices within 5 m",
}
"""``bench.own_scans.CASES`` -> what the case does (a case not here is shown by its name)."""


def own_scans(results: Results) -> list[str]:
    """``own_scans.json``, per case of ``cases`` and per scan (``, ``-separated): ``view.facing``
    and ``view.colours`` (``colour``/``grey``), the vertices ``acquire`` dropped (the sum of
    ``dropped.*``, when any), ``landmark_error_mm_median`` and in brackets
    ``template_landmark_error_mm_median``, ``flame_scan_to_model_mm_median``,
    ``scan_to_registration_mm_median`` / ``scan_to_registration_mm_p95``. A scan whose face
    was not found (``detected`` false) shows ``not found`` and its figures ``-``."""
    name = "own_scans.json"
    lines = header(
        "case", "view found", "landmarks as detected, mm (on the template's convention)", "FLAME fit scan to model, mm",
        "registration median / p95, mm",
    )  # fmt: skip
    for case, scans in results.get(name, "cases").items():
        keys = [("cases", case, scan) for scan in scans]
        found = [bool(results.get(name, *key, "detected")) for key in keys]

        def figure(text: Callable[[tuple[str, ...]], str]) -> str:
            return ", ".join(text(key) if ok else "-" for key, ok in zip(keys, found))

        def view(key: tuple[str, ...]) -> str:
            colours = "colour" if results.get(name, *key, "view", "colours") else "grey"
            return f"{results.get(name, *key, 'view', 'facing')} {colours}"

        views = [view(key) if ok else "not found" for key, ok in zip(keys, found)]
        dropped = [sum(results.number(name, *key, "dropped", kind) for kind in results.get(name, *key, "dropped")) for key in keys]
        shown = per_scan(views)
        if any(dropped):
            shown += f" ({per_scan([f'{n:.0f}' for n in dropped])} vertices dropped)"
        lines.append(
            row(
                CASE_LABELS.get(case, case.replace("_", " ")),
                shown,
                f"{figure(lambda k: fixed(results.number(name, *k, 'landmark_error_mm_median')))}"
                f" ({figure(lambda k: fixed(results.number(name, *k, 'template_landmark_error_mm_median')))})",
                figure(lambda k: fixed(results.number(name, *k, "flame_scan_to_model_mm_median"))),
                figure(
                    lambda k: f"{fixed(results.number(name, *k, 'scan_to_registration_mm_median'), 3)}"
                    f" / {fixed(results.number(name, *k, 'scan_to_registration_mm_p95'))}"
                ),
            )
        )
    return lines


def real_scans(results: Results) -> list[str]:
    """``real_scans.json``: per scan of ``scans``, ``vertices``, ``colours``, ``seconds``,
    ``residual_mm_median`` and of ``surface_match`` ``chamfer_l1_mm``,
    ``normal_consistency``, ``fscore_1mm``, ``footprint_share`` (``-`` where it is null), and
    ``meets_bar``; the model's ``folder``, ``source`` and ``code_version``, and ``bar``."""
    name = "real_scans.json"
    model = f"{results.get(name, 'model', 'folder')} ({results.get(name, 'model', 'source')} data, code {str(results.get(name, 'model', 'code_version'))[:10]})"
    lines = header(
        f"scan, fitted with {model}", "vertices", "colours", "fit s", "residual median, mm", "L1-Chamfer, mm",
        "N.C.", "F@1mm", "fit share over the scan", "bar",
    )  # fmt: skip
    bar = f"N.C. >= {results.number(name, 'bar', 'normal_consistency'):g} and F@1mm >= {results.number(name, 'bar', 'fscore_1mm'):g}"
    for scan in results.get(name, "scans"):
        key = ("scans", scan)
        match = (*key, "surface_match")
        matched = results.get(name, *match) is not None  # None: the fit had no footprint to compare on
        figures = [
            fixed(results.number(name, *match, "chamfer_l1_mm")), fixed(results.number(name, *match, "normal_consistency"), 3),
            fixed(results.number(name, *match, "fscore_1mm"), 3), fixed(results.number(name, *match, "footprint_share")),
        ] if matched else ["-"] * 4  # fmt: skip
        lines.append(row(
            scan, count(results.number(name, *key, "vertices")), "yes" if results.get(name, *key, "colours") else "no",
            fixed(results.number(name, *key, "seconds"), 0), fixed(results.number(name, *key, "residual_mm_median")),
            *figures, f"{bar}: {'met' if results.get(name, *key, 'meets_bar') else 'not met'}",
        ))  # fmt: skip
    return lines


@dataclass(frozen=True)
class Table:
    render: Callable[[Results], list[str]]
    files: tuple[str, ...]
    """The result files it reads (named in ``--check``'s lines)."""


def scaleout(results: Results) -> list[str]:
    """``scaleout.json``: ``stage``, ``scans``, of ``stage_runs.{in_process, pool, dask}``
    ``slots``, ``wall_seconds``, ``scans_per_second``, ``speed_up``, ``work_seconds_per_scan``
    and ``overhead_seconds_per_scan``; ``cluster.start_seconds``; of
    ``training.{nproc_1, nproc_2}`` ``points_per_second`` and ``speed_up`` (2 only); and
    ``projection.hours`` for each worker count it holds."""
    name = "scaleout.json"
    stage, scans = results.get(name, "stage"), count(results.number(name, "scans"))
    modes = (("in_process", "one process"), ("pool", "local pool"), ("dask", "Dask scheduler + worker processes"))
    lines = header(
        f"{stage}, {scans} scans", "slots", "wall s", "scans/s", "speed-up", "work s per scan", "overhead s per scan"
    )
    for key, label in modes:
        run = ("stage_runs", key)
        lines.append(row(
            label, count(results.number(name, *run, "slots")), fixed(results.number(name, *run, "wall_seconds")),
            fixed(results.number(name, *run, "scans_per_second")), f"{fixed(results.number(name, *run, 'speed_up'))}x",
            fixed(results.number(name, *run, "work_seconds_per_scan")),
            fixed(results.number(name, *run, "overhead_seconds_per_scan"), 3),
        ))  # fmt: skip
    lines += ["", *header("identity training under torchrun", "processes", "points/s", "speed-up")]
    for processes in (1, 2):
        run = ("training", f"nproc_{processes}")
        speed_up = f"{fixed(results.number(name, *run, 'speed_up'))}x" if processes > 1 else "1.00x"
        lines.append(row("", str(processes), count(results.number(name, *run, "points_per_second")), speed_up))
    hours = results.get(name, "projection", "hours")
    workers = sorted(hours, key=int)
    lines += ["", *header("paper's 3,700 scans (255 subjects), hours on N workers", *(f"N = {n}" for n in workers))]
    lines.append(row(
        "render .. arap_refine and flame_fit, at the default run's per-item seconds, Dask overhead added",
        *(fixed(results.number(name, "projection", "hours", n)) for n in workers),
    ))  # fmt: skip
    return lines


TABLES: dict[str, Table] = {
    "frontend": Table(frontend, ("frontend.json", "frontend_ict.json")),
    "registration": Table(registration, ("registration.json",)),
    "model": Table(model, ("identity_network.json", "marching.json")),
    "identity-spread": Table(identity_spread, ("identity_spread.json",)),
    "identity-spread-held-out": Table(identity_spread_held_out, ("identity_spread_held_out.json",)),
    "own-scans": Table(own_scans, ("own_scans.json",)),
    "scaleout": Table(scaleout, ("scaleout.json",)),
    "real-scans": Table(real_scans, ("real_scans.json",)),
}
"""marker name -> its table."""


def regenerate(doc: str, results: Results) -> tuple[str, list[str]]:
    """``doc`` with every marked table rendered afresh, and the names of those that changed.

    Raises:
        TableError: a marker names no table of :data:`TABLES`, or a result file or key is missing.
    """
    stale: list[str] = []

    def rendered(found: re.Match[str]) -> str:
        name = found["name"]
        if name not in TABLES:
            raise TableError(f"bench-table {name!r}: no such table (known: {', '.join(TABLES)})")
        body = "\n" + "\n".join(TABLES[name].render(results)) + "\n\n"  # blank lines: the markers stay out of the table
        if body != found["body"]:
            stale.append(name)
        return found["open"] + body + found["close"]

    return _BLOCK.sub(rendered, doc), stale


def check_lines(doc: str, results: Results, doc_name: str = "docs/benchmarks.md") -> list[str]:
    """One line per table of :data:`TABLES` that ``doc`` has out of date or lacks; none when it matches."""
    _, stale = regenerate(doc, results)
    lines = [
        f"{doc_name}: table {name!r} is out of date with {shown(results.folder)}/{', '.join(TABLES[name].files)};"
        " run `python tools/bench_tables.py`"
        for name in stale
    ]
    return lines + missing_marker_lines(doc, doc_name)


def missing_marker_lines(doc: str, doc_name: str) -> list[str]:
    """One line per table of :data:`TABLES` whose markers ``doc`` lacks (so it is never rendered)."""
    present = {found["name"] for found in _BLOCK.finditer(doc)}
    return [f"{doc_name}: table {name!r} has no <!-- bench-table: {name} --> markers" for name in TABLES if name not in present]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python tools/bench_tables.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 naming each table out of date")
    parser.add_argument("--doc", type=Path, default=DOC, help="the page (default: docs/benchmarks.md)")
    parser.add_argument("--results", type=Path, default=RESULTS, help="the result files' folder (default: bench/results)")
    args = parser.parse_args(argv)
    try:
        doc = args.doc.read_text()
        results = Results(args.results)
        if args.check:
            lines = check_lines(doc, results, shown(args.doc))
            for line in lines:
                print(line)
            return 1 if lines else 0
        text, stale = regenerate(doc, results)
        if stale:
            with atomic_path(args.doc) as tmp:
                tmp.write_text(text)
        print(f"bench_tables: {shown(args.doc)}: {len(stale)} table(s) rewritten{': ' + ', '.join(stale) if stale else ''}")
        missing = missing_marker_lines(doc, shown(args.doc))
        for line in missing:
            print(line)
        return 1 if missing else 0
    except (TableError, OSError) as error:
        print(f"bench_tables: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
