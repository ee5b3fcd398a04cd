"""Inspect one scan: what every stage produced for it (paths, sizes, key numbers, failures),
the registration's quality from the scan alone, and one contact-sheet PNG of the stage
previews (the registration previews are heat maps of the distance to the scan, in mm);
with ``--html``, a page that shows the scan, its landmarks and fits in 3D, offline.

    python -m tools.inspect_scan 000/neutral_open [--html]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nphm_core.pipeline.errors import ParamsError
from nphm_core.pipeline.layout import Layout, ScanId, safe_name
from nphm_core.pipeline.params import load_params_file, parse_section
from nphm_core.pipeline.runner import read_report
from nphm_core.registration.config import ArapRefineParams
from nphm_core.registration.metrics import scan_quality
from nphm_core.registration.scan_viewer import write_scan_viewer
from nphm_core.scans.inspect import format_summary, summarise, write_contact_sheet
from nphm_core.scans.viewer import ViewerError


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m tools.inspect_scan", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scan", help="<subject>/<expression> (the folder names or their safe ids; <subject>/- for a subject folder that failed)")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root")
    parser.add_argument(
        "--html",
        action="store_true",
        help="also write a 3D page beside the contact sheet: the scan, its landmarks, the FLAME fit and "
        "the registration coloured by its distance to the scan (opens offline in any browser)",
    )
    args = parser.parse_args(argv)
    layout = Layout(args.root.resolve())
    acquired = {record.item: record for record in read_report(layout, "acquire").records}
    wanted = "/".join(part if part == "-" else safe_name(part) for part in args.scan.strip("/").split("/"))
    if "/" not in wanted and f"{wanted}/-" in acquired:
        wanted = f"{wanted}/-"
    record = acquired.get(wanted)
    if record is not None and not record.ok and (wanted.endswith("/-") or not layout.record("acquire", ScanId.parse(wanted)).exists()):
        # refused when the folder was listed: no scan folder of its own to summarise
        kind = "subject" if wanted.endswith("/-") else "scan"
        print(f"{kind} {wanted.removesuffix('/-')}: acquire: {record.status} - {record.reason}")
        return
    if wanted not in acquired:
        known = ", ".join(sorted(acquired)[:8]) + (" ..." if len(acquired) > 8 else "")
        print(f"inspect: no scan {args.scan!r} in {layout.report('acquire')} (its scans: {known or 'none yet'})", file=sys.stderr)
        raise SystemExit(2)
    scan = ScanId.parse(wanted)
    summaries = summarise(layout, scan)
    print(format_summary(scan, summaries, layout.root))
    params = layout.root / "params.yaml"
    try:
        subdivisions = parse_section(load_params_file(params) if params.exists() else {}, "arap_refine", ArapRefineParams).subdivisions
    except ParamsError as error:
        print(f"inspect: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    for stage, figures in scan_quality(layout, scan, subdivisions).items():
        print(f"  {stage}, from the scan alone (the heat map in its preview, mm):")
        for key, value in figures.items():
            print(f"      {key}: {value:.4g}")
    sheet = write_contact_sheet(layout, scan, summaries)
    print(f"contact sheet: {sheet}" if sheet else "no previews yet", file=sys.stdout)
    if args.html:
        try:
            print(f"3D view: {write_scan_viewer(layout, scan)}")
        except (ViewerError, FileNotFoundError) as error:
            print(f"inspect: {error}", file=sys.stderr)
            raise SystemExit(1) from None


if __name__ == "__main__":
    main()
