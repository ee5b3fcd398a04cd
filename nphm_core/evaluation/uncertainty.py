"""How far a mean over held-out scans can be trusted: a bootstrap over people.

The scans of one person are not independent draws (one identity, one registration, one
fitted identity code), so the resampled unit is the person: each draw picks as many people
as were held out, with replacement, and takes the mean over all their scans. The interval
is the 2.5th and 97.5th percentile of those means. A difference between two methods is
resampled the same way, on the scans both fitted, with the same people in each draw for
both methods (a paired bootstrap), so that what the people share cancels.

With few people the interval is coarse (2 people give at most 3 distinct means); it says
that the evidence is thin rather than hiding it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

DRAWS = 2000
"""Bootstrap draws per interval."""

LEVEL = 0.95
"""The intervals' coverage."""


@dataclasses.dataclass(frozen=True)
class Interval:
    """A 95 % bootstrap interval of a mean (or of a difference of means), in the values' unit."""

    low: float
    high: float

    def excludes_zero(self) -> bool:
        return self.low > 0.0 or self.high < 0.0


def interval_cell(bounds: list[float] | None) -> str:
    """A table cell for an interval's ``[low, high]`` (as the metrics JSON holds it), mm."""
    return "-" if bounds is None else f"[{bounds[0]:.3f}, {bounds[1]:.3f}]"


def _person_sums(values: dict[str, float], people: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per person in ``people``: the sum of its scans' values and its scan count."""
    sums = np.zeros(len(people))
    counts = np.zeros(len(people))
    index = {person: i for i, person in enumerate(people)}
    for scan, value in values.items():
        i = index[person_of(scan)]
        sums[i] += value
        counts[i] += 1
    return sums, counts


def person_of(scan: str) -> str:
    """``"<subject>/<expression>"`` -> ``"<subject>"``."""
    return scan.split("/", 1)[0]


def _draws(people: int, seed: int) -> np.ndarray:
    """(DRAWS, people) int: the people each draw takes, with replacement."""
    return np.random.default_rng(seed).integers(0, people, size=(DRAWS, people))


def _percentiles(means: np.ndarray) -> Interval:
    tail = (1.0 - LEVEL) / 2.0 * 100.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return Interval(float(low), float(high))


def mean_interval(values: dict[str, float], seed: int) -> Interval | None:
    """The interval of the mean of ``values`` ({scan name: value}) over people; None without
    any value."""
    if not values:
        return None
    people = sorted({person_of(scan) for scan in values})
    sums, counts = _person_sums(values, people)
    picks = _draws(len(people), seed)
    return _percentiles(sums[picks].sum(axis=1) / counts[picks].sum(axis=1))


def difference_interval(a: dict[str, float], b: dict[str, float], seed: int) -> Interval | None:
    """The interval of mean(a) - mean(b) over the scans both have, people resampled together
    for both; None when they share no scan."""
    shared = sorted(a.keys() & b.keys())
    if not shared:
        return None
    return mean_interval({scan: a[scan] - b[scan] for scan in shared}, seed)
