"""Typed, validated sections of ``params.yaml``.

Each stage validates the sections it reads into frozen pydantic models at start. An
unknown key, a wrong type or an out-of-range value raises :class:`ParamsError` with one
line naming the key (``render.width: Input should be greater than 0``). Field
descriptions double as the stages' ``--help`` text.
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Literal, TypeVar

import pydantic
import yaml
from pydantic import BaseModel, ConfigDict, Field

from nphm_core.pipeline.errors import ParamsError, one_line

SectionT = TypeVar("SectionT", bound="Section")


NOT_A_RESULT = {"not_a_result": True}
"""``json_schema_extra`` of a field that changes how a stage runs, never what it computes
(workers, logging and checkpoint cadence): it is left out of every fingerprint and of the
stage's DVC params, so changing it reruns nothing."""

OUTSIDE_RUN = {"outside_run": True}
"""``json_schema_extra`` of a training field that changes the result but not the path of the
weights: the schedule's length (raising it continues from the last checkpoint) and what is
computed after training (reconstruction sizes, previews). It is left out of the training
run's identity, so a checkpoint survives a change of it."""


def _field_flag(info, flag: str) -> bool:
    extra = info.json_schema_extra
    return isinstance(extra, dict) and flag in extra


class Section(BaseModel):
    """Base of every params section: immutable, no unknown keys, no type coercion surprises."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)

    def result_dump(self, run_identity: bool = False) -> dict:
        """The values that change the stage's result, as JSON types, nested sections included:
        every field but those marked :data:`NOT_A_RESULT` (and, with ``run_identity``,
        those marked :data:`OUTSIDE_RUN`)."""
        out = {}
        for name, info in type(self).model_fields.items():
            if _field_flag(info, "not_a_result") or (run_identity and _field_flag(info, "outside_run")):
                continue
            value = getattr(self, name)
            out[name] = value.result_dump(run_identity) if isinstance(value, Section) else _json(value)
        return out


def _json(value):
    return pydantic.TypeAdapter(type(value)).dump_python(value, mode="json")


def result_keys(name: str, model: type[Section]) -> list[str]:
    """The dotted ``params.yaml`` keys of section ``name`` that change a result: the section
    itself when none of its fields is :data:`NOT_A_RESULT`, otherwise its fields one by one
    (the list a stage's ``params`` in ``dvc.yaml`` must give)."""
    keys = []
    for field, info in model.model_fields.items():
        if _field_flag(info, "not_a_result"):
            continue
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, Section):
            keys += result_keys(f"{name}.{field}", annotation)
        else:
            keys.append(f"{name}.{field}")
    every = [f"{name}.{field}" for field in model.model_fields]
    return [name] if keys == every else keys


class ExecutorParams(Section):
    workers: int = Field(
        2,
        ge=1,
        le=512,
        description="Local worker processes for per-scan stages (1 runs in-process).",
        json_schema_extra=NOT_A_RESULT,
    )
    scheduler: str | None = Field(
        None,
        description="Address of a Dask distributed scheduler (tcp://host:port); when set, scans run there.",
        json_schema_extra=NOT_A_RESULT,
    )


class BaseParams(Section):
    seed: int = Field(0, ge=0, description="Seed for every random choice in the pipeline.")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="Torch device; auto picks CUDA when present.")
    threads: int = Field(
        1,
        ge=1,
        le=256,
        description="Threads each item's computation uses (torch, BLAS, OpenMP), whatever the machine's cores: a "
        "float result repeats to the bit only for the same count. Per-scan stages run executor.workers items at "
        "once with this many each; training uses it per process.",
    )
    executor: ExecutorParams = Field(
        default_factory=ExecutorParams, description="Where per-scan work runs.", json_schema_extra=NOT_A_RESULT
    )


def select(section: Section, keys: list[str]) -> dict:
    """The result values of ``section`` under the dotted ``keys`` (``""``: all of it)."""
    values = section.result_dump()
    out = {}
    for key in keys:
        value = values
        for part in filter(None, key.split(".")):
            value = value[part]
        out[key] = value
    return out


SECTION_NAMES = (
    "base", "data", "render", "landmarks", "backproject", "rigid_align", "flame_fit", "arap_refine", "split",
    "sample_sdf", "nphm", "npm", "imface", "train_pca", "tune_pca", "train_identity", "train_expression", "evaluate",
)  # fmt: skip
"""Every top-level section of ``params.yaml`` (``tests/test_declarations.py`` checks it
against the stages' schemas): a section of another name is a typo, not one to ignore."""


def load_params_file(path: Path | str) -> dict:
    """Read ``params.yaml`` into a plain dict, with a one-line error on YAML problems and on
    a section no stage reads (``splt``: a typo that would silently run on the defaults)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ParamsError(f"{path}: cannot read params ({one_line(error)})") from error
    if not isinstance(data, dict):
        raise ParamsError(f"{path}: expected a mapping of sections at the top level")
    for name in data:
        if name not in SECTION_NAMES:
            near = difflib.get_close_matches(str(name), SECTION_NAMES, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else f"; the sections are {', '.join(SECTION_NAMES)}"
            raise ParamsError(f"{path}: unknown section {name!r}{hint}")
    return data


def parse_section(params: dict, name: str, model: type[SectionT]) -> SectionT:
    """Validate ``params[name]`` into ``model``; a missing section takes the defaults."""
    raw = params.get(name, {})
    if raw is None:
        raw = {}
    try:
        return model.model_validate(raw)
    except pydantic.ValidationError as error:
        first = error.errors()[0]
        key = ".".join(str(part) for part in (name, *first["loc"]))
        got = first.get("input")
        shown = "" if isinstance(got, dict) else f" (got {got!r})"
        message = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
        raise ParamsError(f"params: {key}: {message}{shown}") from None


def describe_section(name: str, model: type[Section], defaults: Section | None = None) -> str:
    """Human-readable list of a section's keys, types, defaults and descriptions (for --help);
    ``defaults`` gives the values to show (default: the section's own defaults)."""
    defaults = model() if defaults is None else defaults
    lines = [f"{name}:"]
    for field_name, info in model.model_fields.items():
        value = getattr(defaults, field_name)
        if isinstance(value, Section):
            nested = describe_section(field_name, type(value), value)
            lines.append("\n".join("  " + line for line in nested.split("\n")))
            continue
        type_name = getattr(info.annotation, "__name__", str(info.annotation)).replace("typing.", "")
        rerun = " [reruns nothing]" if _field_flag(info, "not_a_result") else ""
        rerun += " [keeps the checkpoint]" if _field_flag(info, "outside_run") else ""
        lines.append(f"  {field_name} ({type_name}, default {value!r}): {info.description}{rerun}")
    return "\n".join(lines)
