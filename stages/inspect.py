"""Inspect one scan: what every stage produced for it (paths, sizes, key numbers, failures),
and one contact-sheet PNG of the stage previews.

    python -m stages.inspect 000/neutral_open
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nphm_core.core.inspect import format_summary, summarise, write_contact_sheet
from nphm_core.core.layout import Layout, ScanId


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
    sheet = write_contact_sheet(layout, scan, summaries)
    print(f"contact sheet: {sheet}" if sheet else "no previews yet", file=sys.stdout)


if __name__ == "__main__":
    main()
