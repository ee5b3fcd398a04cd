"""How far a run's metrics may sit from the committed ones, and the check that says whether they do.

On the machine that made them, a rerun gives every committed figure to the bit (the
outputs depend only on their inputs, ``base.threads`` fixes the float sums). On another
CPU or BLAS the kernels round differently, and what a run trains and fits from those
roundings moves further. The tolerance file names, per metric, how far it may move, each
rule with the measurement behind it::

    default: {abs: 1.0e-6, why: ...}
    rules:
      - match: "evaluate.*chamfer*"     # fnmatch on "<stage>.<key>.<key>...", first match wins
        abs: 0.05                       # and/or rel: a fraction of the committed value
        measured: 0.012                 # the largest difference seen in the measurement
        why: "..."

A metric passes when ``|fresh - committed| <= max(abs, rel * |committed|)``. Timing keys
(:func:`~nphm_core.pipeline.runner.is_timing_key`) are not compared; a key present on one
side only, or null on one side only, fails.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
from pathlib import Path
from typing import Any

import yaml

from nphm_core.pipeline.errors import ParamsError, one_line
from nphm_core.pipeline.runner import is_timing_key


@dataclasses.dataclass(frozen=True)
class Tolerance:
    match: str
    abs: float = 0.0
    rel: float = 0.0
    measured: float | None = None
    why: str = ""

    def allowed(self, committed: float) -> float:
        return max(self.abs, self.rel * abs(committed))


@dataclasses.dataclass(frozen=True)
class Tolerances:
    default: Tolerance
    rules: tuple[Tolerance, ...]

    def rule(self, key: str) -> Tolerance:
        return next((rule for rule in self.rules if fnmatch.fnmatchcase(key, rule.match)), self.default)


def load_tolerances(path: Path) -> Tolerances:
    """Read a tolerance file (see the module docstring); one line naming the file and the
    problem when it does not parse."""
    try:
        data = yaml.safe_load(Path(path).read_text())
        default = Tolerance(match="*", **data["default"])
        rules = tuple(Tolerance(**rule) for rule in data.get("rules", []))
    except (OSError, yaml.YAMLError, KeyError, TypeError) as error:
        raise ParamsError(f"{path}: not a tolerance file ({one_line(error)})") from None
    return Tolerances(default, rules)


def metric_leaves(data: Any, prefix: str) -> dict[str, Any]:
    """``{"<prefix>.<key>...": value}`` for every number, string, bool or null under ``data``,
    timing keys left out (lists count by position)."""
    out: dict[str, Any] = {}
    if isinstance(data, dict):
        for key, value in data.items():
            if not is_timing_key(str(key)):
                out.update(metric_leaves(value, f"{prefix}.{key}"))
    elif isinstance(data, list):
        for index, value in enumerate(data):
            out.update(metric_leaves(value, f"{prefix}.{index}"))
    else:
        out[prefix] = data
    return out


@dataclasses.dataclass(frozen=True)
class Difference:
    key: str
    committed: Any
    fresh: Any
    difference: float | None
    allowed: float | None
    ok: bool


def compare(committed: dict[str, Any], fresh: dict[str, Any], tolerances: Tolerances) -> list[Difference]:
    """Every leaf of two sets of metrics (stage name -> its metrics JSON), compared."""
    left = {k: v for stage, data in committed.items() for k, v in metric_leaves(data, stage).items()}
    right = {k: v for stage, data in fresh.items() for k, v in metric_leaves(data, stage).items()}
    out = []
    for key in sorted(left.keys() | right.keys()):
        a, b = left.get(key, _MISSING), right.get(key, _MISSING)
        numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (a, b))
        if numbers and math.isfinite(a) and math.isfinite(b):
            allowed = tolerances.rule(key).allowed(a)
            difference = abs(b - a)
            out.append(Difference(key, a, b, difference, allowed, difference <= allowed))
        else:
            out.append(Difference(key, a, b, None, None, a == b and a is not _MISSING))
    return out


class _Missing:
    def __repr__(self) -> str:
        return "missing"


_MISSING = _Missing()
