"""The split of subjects into training and held-out (evaluation) sets."""

from __future__ import annotations

from collections.abc import Iterable

from pydantic import Field

from nphm_core.pipeline.errors import ParamsError
from nphm_core.pipeline.layout import SubjectId
from nphm_core.pipeline.params import Section


def split_subjects(subjects: Iterable[SubjectId], held_out: int) -> tuple[list[SubjectId], list[SubjectId]]:
    """(training, held_out): the last ``held_out`` subjects in sorted order are held out.

    Sorting makes the split independent of the order in which stages list subjects.

    Raises:
        ParamsError: no subject would be left for training (one line naming the key).
    """
    ordered = sorted(set(subjects))
    if held_out >= len(ordered):
        raise ParamsError(
            f"params: split.held_out: {held_out} held out, but there are only {len(ordered)} subjects "
            "(at least one must be left for training)"
        )
    cut = len(ordered) - held_out
    return ordered[:cut], ordered[cut:]


class SplitParams(Section):
    """Which subjects training never sees (the evaluation issue fits models to them)."""

    held_out: int = Field(
        2, ge=0, le=10000, description="The last N subjects (sorted ids) are held out from every training stage."
    )
