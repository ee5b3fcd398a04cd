"""Use a trained model from the command line: save a model folder that travels, sample
random heads, mesh a training subject (with an expression), interpolate two identities,
transfer an expression onto another head.

    python -m stages.head_model save my_model/              # from this project's data/
    python -m stages.head_model sample out/ --count 8 --model-dir my_model/
    python -m stages.head_model mesh out/ --identity 003 --expression 001/smile --resolution 256
    python -m stages.head_model interpolate out/ --identity 000 --to 003 --steps 5
    python -m stages.head_model transfer out/ --expression 001/smile --identity 003

Meshes go to ``<out>/*.ply`` (canonical frame, NPHM units), the codes of each to
``<out>/codes.json``, renders of them all to ``<out>/sheet.png``; every file is written
atomically. A tool, not a DVC stage: it reads the training stages' artifacts (or a model
folder) and writes where it is told.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import torch

from nphm_core.api import HeadModel
from nphm_core.core.atomic import atomic_path, write_json
from nphm_core.core.errors import ParamsError, WriteError
from nphm_core.core.previews import grid, label, render_mesh, save_png


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m stages.head_model", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model-dir", type=Path, help="a model folder (from `save`); default: this project's trained model")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="project root whose data/ holds the trained model")
    parser.add_argument("--model", default="nphm", choices=["nphm", "npm"], help="which of the project's models")
    commands = parser.add_subparsers(dest="command", required=True)
    save = commands.add_parser("save", help="write a model folder (config, weights, code statistics, model card)")
    save.add_argument("out", type=Path)
    for name, text in (
        ("sample", "random heads from the training codes' Gaussian"),
        ("mesh", "one training subject's head, optionally posed by a training scan's expression"),
        ("interpolate", "heads between two training subjects"),
        ("transfer", "a training scan's expression on a training subject's head"),
    ):
        command = commands.add_parser(name, help=text)
        command.add_argument("out", type=Path, help="folder for the meshes, codes.json and sheet.png")
        command.add_argument("--resolution", type=int, default=128, help="marching cubes points per axis (at least)")
        if name == "sample":
            command.add_argument("--count", type=int, default=4, help="heads to draw")
            command.add_argument("--seed", type=int, default=0, help="seed of the draw")
            command.add_argument("--expressions", action="store_true", help="also draw an expression for each")
        if name in ("mesh", "interpolate", "transfer"):
            command.add_argument("--identity", required=True, help="a training subject (its id, or its index)")
        if name in ("mesh", "transfer"):
            command.add_argument("--expression", required=name == "transfer", help="a training scan <subject>/<expression> (or its index)")
        if name == "interpolate":
            command.add_argument("--to", required=True, help="the other training subject")
            command.add_argument("--steps", type=int, default=5, help="heads from one to the other, both included")
    return parser


def _pick(names: list[str], codes: torch.Tensor, wanted: str, what: str) -> torch.Tensor:
    """The code of ``wanted``: a name in ``names`` or an index."""
    if wanted in names:
        return codes[names.index(wanted)]
    if wanted.isdigit() and int(wanted) < len(names):
        return codes[int(wanted)]
    shown = ", ".join(names[:8]) + (" ..." if len(names) > 8 else "")
    raise ParamsError(f"no training {what} {wanted!r}; the model has {len(names)}: {shown}")


def _heads(model: HeadModel, args: argparse.Namespace) -> dict[str, tuple[torch.Tensor, torch.Tensor | None]]:
    """name -> (identity code, expression code or None) of every head to write."""
    if args.command == "sample":
        identities = model.sample_identity(args.count, args.seed)
        expressions = model.sample_expression(args.count, args.seed + 1) if args.expressions else [None] * args.count
        return {f"sample_{i:03d}": (identity, expression) for i, (identity, expression) in enumerate(zip(identities, expressions))}
    identity = _pick(model.subjects, model.identity_codes, args.identity, "subject")
    if args.command == "interpolate":
        other = _pick(model.subjects, model.identity_codes, args.to, "subject")
        path = model.interpolate(identity, other, torch.linspace(0.0, 1.0, args.steps).numpy())
        return {f"step_{i:03d}": (code, None) for i, code in enumerate(path)}
    expression = _pick(model.scans, model.expression_codes, args.expression, "scan") if args.expression else None
    return {"head": (identity, expression)}


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        model = HeadModel.load(args.model_dir) if args.model_dir else HeadModel.from_project(args.root.resolve(), args.model)
        if args.command == "save":
            print(f"head_model: model folder {model.save(args.out)}")
            return
        if args.resolution < 2:
            raise ParamsError(f"--resolution must be at least 2, got {args.resolution}")
        for option in ("count", "steps"):
            if getattr(args, option, 1) < 1:
                raise ParamsError(f"--{option} must be at least 1, got {getattr(args, option)}")
        renders, codes = [], {}
        for name, (identity, expression) in _heads(model, args).items():
            mesh = model.mesh(identity, expression, args.resolution)
            with atomic_path(args.out / f"{name}.ply") as tmp:
                mesh.export(tmp)
            codes[name] = {"identity": identity.tolist(), "expression": None if expression is None else expression.tolist()}
            renders.append(label(render_mesh(mesh.vertices, mesh.faces), name))
        write_json(args.out / "codes.json", {"frame": "canonical NPHM units", "heads": codes})
        save_png(args.out / "sheet.png", grid(renders, min(4, len(renders))))
    except (ParamsError, WriteError, ValueError) as error:
        print(f"head_model: {error}", file=sys.stderr)
        raise SystemExit(2 if isinstance(error, ParamsError) else 1) from None
    print(f"head_model: {len(codes)} meshes, codes.json and sheet.png in {args.out}")


if __name__ == "__main__":
    main()
