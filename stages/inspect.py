"""Inspect one scan: what every stage produced for it (paths, sizes, key numbers, failures),
the registration's quality from the scan alone, and one contact-sheet PNG of the stage
previews (the registration previews are heat maps of the distance to the scan, in mm).

    python -m stages.inspect 000/neutral_open
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nphm_core.core.inspect import format_summary, summarise, write_contact_sheet
from nphm_core.core.layout import Layout, ScanId
from nphm_core.core.params import load_params_file, parse_section
from nphm_core.registration.config import ArapRefineParams
from nphm_core.registration.metrics import scan_quality


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m stages.inspect", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scan", help="<subject>/<expression>")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root")
    args = parser.parse_args(argv)
    try:
        scan = ScanId.parse(args.scan)
    except ValueError as error:
        parser.error(str(error))
    layout = Layout(args.root.resolve())
    summaries = summarise(layout, scan)
    print(format_summary(scan, summaries, layout.root))
    params = layout.root / "params.yaml"
    subdivisions = parse_section(load_params_file(params) if params.exists() else {}, "arap_refine", ArapRefineParams).subdivisions
    for stage, figures in scan_quality(layout, scan, subdivisions).items():
        print(f"  {stage}, from the scan alone (the heat map in its preview, mm):")
        for key, value in figures.items():
            print(f"      {key}: {value:.4g}")
    sheet = write_contact_sheet(layout, scan, summaries)
    print(f"contact sheet: {sheet}" if sheet else "no previews yet", file=sys.stdout)


if __name__ == "__main__":
    main()
