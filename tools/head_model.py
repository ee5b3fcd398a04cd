"""Use a trained model from the command line: save a model folder that travels, sample
random heads, mesh a training subject (with an expression), interpolate two identities,
transfer an expression onto another head, fit the model to your own scans of a person.

    python -m tools.head_model save my_model/              # from this project's data/
    python -m tools.head_model --model-dir my_model/ sample out/ --count 8
    python -m tools.head_model mesh out/ --identity 003 --expression 001/smile --resolution 256
    python -m tools.head_model interpolate out/ --identity 000 --to 003 --steps 5
    python -m tools.head_model transfer out/ --expression 001/smile --identity 003
    python -m tools.head_model fit out/ person/ --units auto --mode joint

Meshes go to ``<out>/*.ply`` (canonical frame, NPHM units), the codes of each to
``<out>/codes.json``, renders of them all to ``<out>/sheet.png``, each captioned with what
it is (the identities and t of an interpolation; transfer's source, target and result;
each fitted scan, coloured by its distance to the fit in mm, beside the fit with the
median distance and the colours' scale); every file is written
atomically. ``fit`` takes scan files (PLY/OBJ meshes or point clouds, ``.npy`` (N, 3)
points) or a folder of them, one person, the first by name the neutral one; it writes
each fitted mesh twice, ``<scan>.ply`` in the scan's own frame and units and
``<scan>_canonical.ply`` (``<scan>``: the file's stem, with its last folders where stems
repeat), and ``codes.json`` with the codes, the residuals, the similarity
and the landmarks it used, and for each mesh scan how well the fit matches it in its own
frame and mm over the part of the head the scan covers (``surface_match``: L1-Chamfer,
normal consistency, F-scores; :mod:`nphm_core.geometry.footprint`). With ``--html`` each command also writes ``<out>/heads.html``, the
heads side by side in 3D (for ``fit``: each scan with its fit), opening offline in any
browser. A tool, not a DVC stage: it reads the training stages' artifacts (or a model
folder) and writes where it is told.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh

from nphm_core.api import HeadModel
from nphm_core.api.head_model import check_count, check_resolution
from nphm_core.api.observations import as_scan, observation_files, read_observation
from nphm_core.evaluation.config import EvaluateFitParams
from nphm_core.geometry.footprint import compare_on_footprint
from nphm_core.geometry.raycast import MeshRaycaster, closest_points
from nphm_core.geometry.units import MM_PER_CANONICAL_UNIT, MM_PER_UNIT
from nphm_core.pipeline.atomic import atomic_path, write_json
from nphm_core.pipeline.errors import ParamsError, ScanError, WriteError
from nphm_core.scans.previews import (
    colour_bar,
    distance_colours,
    grid,
    label,
    render_mesh,
    save_png,
    side_by_side,
    splat_points,
)
from nphm_core.scans.render import RenderParams, frontal_camera, render_scan
from nphm_core.scans.scan_io import Scan
from nphm_core.scans.viewer import Layer, Panel, ViewerError, write_viewer

SHEET_SIZE = 256
"""Pixels of each image of a fit's sheet."""
SHEET_MAX_MM = 3.0
"""Distance at the top of a fit sheet's colours (red), mm at the template's scale."""

MATCH_SAMPLES = 250_000
"""Surface samples per side of a fit's ``surface_match`` (as many as ``evaluate``'s metrics)."""

logger = logging.getLogger("tools.head_model")

HTML_HELP = "also write heads.html: the heads in 3D side by side, one shared camera (opens offline)"


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description as written; each option's default after its help, unless it has
    none to show (a flag, an option left unset) or its help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default is None or action.default is False or action.default == argparse.SUPPRESS:
            return text
        if "default" in text or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m tools.head_model", description=__doc__, formatter_class=_HelpFormatter, allow_abbrev=False,
    )  # fmt: skip
    parser.add_argument("--model-dir", type=Path, help="a model folder (from `save`); default: this project's trained model")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root whose data/ holds the trained model (default: the current folder)")
    parser.add_argument("--model", default="nphm", choices=["nphm", "npm"], help="which of the project's models")
    commands = parser.add_subparsers(dest="command", required=True)
    save = commands.add_parser("save", formatter_class=_HelpFormatter, help="write a model folder (config, weights, code statistics, model card)")
    save.add_argument("out", type=Path)
    for name, text in (
        ("sample", "random heads from the training codes' Gaussian"),
        ("mesh", "one training subject's head, optionally posed by a training scan's expression"),
        ("interpolate", "heads between two training subjects"),
        ("transfer", "a training scan's expression on a training subject's head"),
    ):
        command = commands.add_parser(name, formatter_class=_HelpFormatter, help=text)
        command.add_argument("out", type=Path, help="folder for the meshes, codes.json and sheet.png")
        command.add_argument("--resolution", type=int, default=128, help="marching cubes points per axis, at least")
        command.add_argument("--html", action="store_true", help=HTML_HELP)
        if name == "sample":
            command.add_argument("--count", type=int, default=4, help="heads to draw")
            command.add_argument("--seed", type=int, default=0, help="seed of the draw")
            command.add_argument("--expressions", action="store_true", help="also pose each head with an expression code drawn from the training expression codes' Gaussian (default: the heads unposed)")
        if name in ("mesh", "interpolate", "transfer"):
            command.add_argument("--identity", required=True, help="a training subject (its id, or its index)")
        if name in ("mesh", "transfer"):
            command.add_argument("--expression", required=name == "transfer", help="a training scan <subject>/<expression> (or its index)")
        if name == "interpolate":
            command.add_argument("--to", required=True, help="the other training subject")
            command.add_argument("--steps", type=int, default=5, help="heads from one to the other, both included")
    fit = commands.add_parser("fit", formatter_class=_HelpFormatter, help="fit the model to scans of one person (the first: the neutral expression)")
    fit.add_argument("out", type=Path, help="folder for the fitted meshes, codes.json and sheet.png")
    fit.add_argument("scans", type=Path, nargs="+", help="scan files, the neutral one first; or one folder of them (its files, not its subfolders; the first by name is the neutral one)")
    fit.add_argument("--units", default="auto", choices=["auto", "um", "mm", "cm", "m"], help="the scans' units (auto: estimated from the face size)")
    fit.add_argument("--mode", default="sequential", choices=["identity", "sequential", "joint"], help="identity alone (first scan), identity then each expression, or all jointly")
    fit.add_argument("--landmarks", type=Path, help="(68, 3) iBUG landmarks of the first scan (.npy or .json), its frame and units; default: found on its render")
    fit.add_argument("--identity-steps", type=int, default=300, help="Adam steps of the identity (and joint) fit")
    fit.add_argument("--expression-steps", type=int, default=300, help="Adam steps of each expression fit")
    fit.add_argument("--points", type=int, default=5000, help="points fitted per scan (mesh surface samples); 1000 of them per step")
    fit.add_argument("--resolution", type=int, default=128, help="marching cubes points per axis, at least")
    fit.add_argument("--seed", type=int, default=0, help="seed of the samples and the point subsets")
    fit.add_argument("--fixed-pose", action="store_true", help="keep the similarity from the landmarks as it is (default: refined with the codes)")
    fit.add_argument("--html", action="store_true", help=HTML_HELP)
    return parser


def _read_landmarks(path: Path) -> np.ndarray:
    try:
        values = np.load(path) if path.suffix.lower() == ".npy" else json.loads(path.read_text())
        landmarks = np.array([[np.nan] * 3 if p is None else p for p in values], dtype=np.float64)
    except (OSError, ValueError, TypeError) as error:
        raise ParamsError(f"{path}: cannot read landmarks ({error})") from None
    if landmarks.shape != (68, 3):
        raise ParamsError(f"{path}: expected (68, 3) iBUG landmarks, got {landmarks.shape}")
    return landmarks


def output_names(paths: list[Path]) -> list[str]:
    """A distinct name per scan file for its outputs: its stem, or, where stems repeat (a
    pipeline's ``<subject>/<expression>/scan.ply``), as many of its last folders as make
    every name distinct, joined by ``_``."""
    paths = [path.resolve() for path in paths]
    for depth in range(max(len(path.parts) for path in paths)):
        names = ["_".join([*path.parent.parts[len(path.parent.parts) - depth :], path.stem]) for path in paths]
        if len(set(names)) == len(names):
            return names
    raise ParamsError(f"the same scan file is given twice: {', '.join(map(str, paths))}")


def _fit(model: HeadModel, args: argparse.Namespace) -> int:
    """Fit the scans, write the meshes, codes.json and sheet.png; the number of meshes."""
    for option in ("identity_steps", "expression_steps", "points"):
        if getattr(args, option) < 1:
            raise ParamsError(f"--{option.replace('_', '-')} must be at least 1, got {getattr(args, option)}")
    files = observation_files(args.scans)
    observations = [read_observation(path) for path in files]
    landmarks = _read_landmarks(args.landmarks) if args.landmarks else None
    params = EvaluateFitParams(
        identity_steps=args.identity_steps, expression_steps=args.expression_steps, batch_points=min(1000, args.points)
    )
    fitted = model.fit(
        observations, landmarks=landmarks, units=args.units, mode=args.mode, params=params, points=args.points,
        resolution=args.resolution, seed=args.seed, refine_pose=not args.fixed_pose, names=[str(path) for path in files],
    )  # fmt: skip
    scans, renders, panels = {}, [], []
    to_scan = fitted.similarity
    for name, path, observation, mesh, code, residual in zip(
        output_names(files), files, observations, fitted.meshes, fitted.expressions, fitted.residual_mm
    ):
        with atomic_path(args.out / f"{name}_canonical.ply") as tmp:
            mesh.export(tmp)
        in_scan_frame = (np.asarray(mesh.vertices) - to_scan.translation) @ to_scan.rotation / to_scan.scale
        with atomic_path(args.out / f"{name}.ply") as tmp:
            trimesh.Trimesh(in_scan_frame, mesh.faces, process=False).export(tmp)
        scans[name] = {
            "scan": str(path),
            "expression": None if code is None else code.tolist(),
            "residual_mm_median": float(np.median(residual)),
            "residual_mm_p95": float(np.percentile(residual, 95)),
        }
        surface = as_scan(observation) if isinstance(observation, Scan) else None
        if surface is not None and len(surface.faces):
            try:
                scans[name]["surface_match"] = compare_on_footprint(
                    in_scan_frame, np.asarray(mesh.faces), surface.vertices, surface.faces,
                    MM_PER_UNIT[fitted.units], MATCH_SAMPLES, np.random.default_rng(args.seed),
                )  # fmt: skip
                logger.info("%s: fit against the scan over its footprint: %s", name, scans[name]["surface_match"])
            except ValueError as error:  # an empty fit or footprint: recorded, the fit itself stands
                scans[name]["surface_match"] = None
                scans[name]["surface_match_error"] = str(error)
                logger.warning("%s: no surface match: %s", name, error)
        camera = frontal_camera(np.asarray(mesh.vertices), RenderParams(width=SHEET_SIZE, height=SHEET_SIZE))
        to_fit = MeshRaycaster(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        if isinstance(observation, Scan):
            scan_vertices = to_scan.apply(observation.vertices)
            colours = distance_colours(closest_points(to_fit, scan_vertices)[1] * MM_PER_CANONICAL_UNIT, SHEET_MAX_MM)
            coloured = Scan(vertices=scan_vertices, faces=observation.faces, vertex_colors=colours)
            seen = render_scan(coloured, camera, shading=0.5, key_light_deg=0.0).rgb
            scan_layer = Layer("scan", scan_vertices, observation.faces, observation.vertex_colors)
        else:
            scan_points = to_scan.apply(observation)
            colours = distance_colours(closest_points(to_fit, scan_points)[1] * MM_PER_CANONICAL_UNIT, SHEET_MAX_MM)
            seen = splat_points(scan_points, camera, colours)
            scan_layer = Layer("scan", scan_points, color="#c04040", point_size=2.0)
        renders.append(
            side_by_side(
                seen,
                render_mesh(mesh.vertices, mesh.faces, camera=camera),
                colour_bar(SHEET_SIZE, SHEET_MAX_MM),
                labels=[f"{name}: distance to the fit", _fit_caption(residual, scans[name].get("surface_match")), ""],
            )
        )
        if args.html:
            fit_layer = Layer("fit", np.asarray(mesh.vertices), np.asarray(mesh.faces), visible=False)
            panels.append(Panel(f"{name}: {np.median(residual):.2f} mm median", [scan_layer, fit_layer]))
    summary = fitted.to_json()
    write_json(
        args.out / "codes.json",
        {
            "frame": "codes of the canonical NPHM frame; <scan>.ply in the scan's frame and units",
            "mode": args.mode,
            "identity": summary["identity"],
            "scans": scans,
            "similarity": summary["similarity"],
            "landmarks": summary["landmarks"],
            "units": fitted.units,
        },
    )
    save_png(args.out / "sheet.png", grid(renders, min(2, len(renders))))
    if args.html:
        write_viewer(args.out / "heads.html", f"fit ({args.mode}), canonical frame", panels)
    return len(scans)


def _fit_caption(residual: np.ndarray, match: dict | None) -> str:
    """A fit's caption on its sheet: the residual, and the match over the scan where there is one."""
    caption = f"fit: {np.median(residual):.2f} mm median"
    if match:
        caption += f"; over the scan F@1mm {match['fscore_1mm']:.2f}, N.C. {match['normal_consistency']:.2f}"
    return caption


def _pick(names: list[str], codes: torch.Tensor, wanted: str, what: str) -> tuple[str, torch.Tensor]:
    """The name and code of ``wanted``: a name in ``names`` or an index."""
    if wanted in names:
        return wanted, codes[names.index(wanted)]
    if wanted.isdigit() and int(wanted) < len(names):
        return names[int(wanted)], codes[int(wanted)]
    shown = ", ".join(names[:8]) + (" ..." if len(names) > 8 else "")
    raise ParamsError(f"no training {what} {wanted!r}; the model has {len(names)}: {shown}")


def _heads(model: HeadModel, args: argparse.Namespace) -> dict[str, tuple[torch.Tensor, torch.Tensor | None, str]]:
    """name -> (identity code, expression code or None, caption on the sheet) of every head to write."""
    if args.command == "sample":
        identities = model.sample_identity(args.count, args.seed)
        expressions = model.sample_expression(args.count, args.seed + 1) if args.expressions else [None] * args.count
        return {
            f"sample_{i:03d}": (identity, expression, f"sample {i}" + ("" if expression is None else " + expression"))
            for i, (identity, expression) in enumerate(zip(identities, expressions))
        }
    subject, identity = _pick(model.subjects, model.identity_codes, args.identity, "subject")
    if args.command == "interpolate":
        to, other = _pick(model.subjects, model.identity_codes, args.to, "subject")
        weights = torch.linspace(0.0, 1.0, args.steps).numpy()
        path = model.interpolate(identity, other, weights)
        return {f"step_{i:03d}": (code, None, f"{subject}->{to} t={t:.2f}") for i, (code, t) in enumerate(zip(path, weights))}
    if not args.expression:
        return {"head": (identity, None, subject)}
    scan, expression = _pick(model.scans, model.expression_codes, args.expression, "scan")
    if args.command == "mesh":
        return {"head": (identity, expression, f"{subject}, {scan}")}
    _, source = _pick(model.subjects, model.identity_codes, scan.split("/")[0], "subject")
    return {
        "source": (source, expression, f"source: {scan}"),
        "target": (identity, None, f"target: {subject}"),
        "head": (identity, expression, f"result: {scan} on {subject}"),
    }


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.command != "save":
            check_resolution(args.resolution)
            for option in ("count", "steps"):
                check_count(getattr(args, option, 1), f"--{option}")
        model = HeadModel.load(args.model_dir) if args.model_dir else HeadModel.from_project(args.root.resolve(), args.model)
        if args.command == "save":
            print(f"head_model: model folder {model.save(args.out)}")
            return
        if args.command == "fit":
            count = _fit(model, args)
            page = ", heads.html" if args.html else ""
            meshes = "1 fitted mesh" if count == 1 else f"{count} fitted meshes"
            print(f"head_model: {meshes} (scan frame and canonical), codes.json, sheet.png{page} in {args.out}")
            return
        renders, codes, panels = [], {}, []
        for name, (identity, expression, caption) in _heads(model, args).items():
            mesh = model.mesh(identity, expression, args.resolution)
            with atomic_path(args.out / f"{name}.ply") as tmp:
                mesh.export(tmp)
            codes[name] = {"identity": identity.tolist(), "expression": None if expression is None else expression.tolist()}
            renders.append(label(render_mesh(mesh.vertices, mesh.faces), caption))
            panels.append(Panel(caption, [Layer("head", np.asarray(mesh.vertices), np.asarray(mesh.faces))]))
        write_json(args.out / "codes.json", {"frame": "canonical NPHM units", "heads": codes})
        save_png(args.out / "sheet.png", grid(renders, min(4, len(renders))))
        if args.html:
            write_viewer(args.out / "heads.html", f"{args.command}, canonical frame", panels)
    except (ParamsError, ScanError, WriteError, ValueError, ViewerError) as error:
        print(f"head_model: {error}", file=sys.stderr)
        raise SystemExit(2 if isinstance(error, ParamsError) else 1) from None
    print(f"head_model: {len(codes)} meshes, codes.json, sheet.png{', heads.html' if args.html else ''} in {args.out}")


if __name__ == "__main__":
    main()
