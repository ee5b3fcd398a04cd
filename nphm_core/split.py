"""The split of subjects into training and held-out (evaluation) sets."""

from __future__ import annotations

from typing import Iterable

from nphm_core.layout import SubjectId


def split_subjects(subjects: Iterable[SubjectId], held_out: int) -> tuple[list[SubjectId], list[SubjectId]]:
    """(training, held_out): the last ``held_out`` subjects in sorted order are held out.

    Sorting makes the split independent of the order in which stages list subjects.

    Raises:
        ValueError: no subject would be left for training.
    """
    ordered = sorted(set(subjects))
    if held_out >= len(ordered):
        raise ValueError(f"split.held_out is {held_out} but there are only {len(ordered)} subjects")
    cut = len(ordered) - held_out
    return ordered[:cut], ordered[cut:]
