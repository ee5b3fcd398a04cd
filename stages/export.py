"""Export the registrations in the NPHM release's layout, and the template model as FLAME
files, for the reference tooling and other people's code:

    python -m stages.export <out> [--numbered]

writes ``<out>/<subject>/<expression>/{scan.ply, flame.ply, registration.ply, s.npy, R.npy,
t.npy}`` (meshes in NPHM space, ``x_nphm = s * x_raw @ R.T + t``), ``<out>/ids.json`` and
``<out>/flame/{FLAME_NEUTRAL.pkl, flame_static_embedding.pkl}`` (``smplx.FLAME(model_path=
<out>/flame, num_expression_coeffs=<the model's>, use_face_contour=False)`` loads them).
A tool, not a DVC stage: it copies what ``arap_refine`` made.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from nphm_core.core.errors import WriteError
from nphm_core.core.layout import Layout
from nphm_core.core.morphable import template_model
from nphm_core.core.runner import read_report
from nphm_core.registration.export import export_flame, export_release


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m stages.export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path, help="folder to write the tree into")
    parser.add_argument("--numbered", action="store_true", help="name folders 000, 001, ... (the reference code parses numbers)")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    layout = Layout(args.root.resolve())
    if not read_report(layout, "arap_refine").ok_items:
        print(f"export: no registered scan in {layout.stage_dir('arap_refine')}; run `dvc repro arap_refine` first", file=sys.stderr)
        raise SystemExit(1)
    try:
        exported = export_release(layout, args.out, args.numbered)
        export_flame(template_model(layout), args.out / "flame")
    except (WriteError, ValueError) as error:
        print(f"export: {error}", file=sys.stderr)
        raise SystemExit(1) from None
    print(f"export: {len(exported)} scans and the FLAME files in {args.out}")


if __name__ == "__main__":
    main()
