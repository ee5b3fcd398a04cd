"""The bootstrap over people: against a naive loop, and on cases whose answer is known."""
from __future__ import annotations

import numpy as np

from nphm_core.evaluation.uncertainty import DRAWS, _draws, difference_interval, mean_interval


def _scans(per_person: dict[str, list[float]]) -> dict[str, float]:
    return {f"{person}/e{i}": value for person, values in per_person.items() for i, value in enumerate(values)}


def test_the_interval_is_the_percentiles_of_the_means_of_resampled_people():
    rng = np.random.default_rng(3)
    per_person = {f"{p:03d}": list(rng.normal(p, 1.0, size=rng.integers(1, 5))) for p in range(7)}
    values = _scans(per_person)
    people = sorted(per_person)
    means = []
    for draw in _draws(len(people), seed=11):  # the same draws, one mean at a time
        picked = [v for i in draw for v in per_person[people[i]]]
        means.append(sum(picked) / len(picked))
    interval = mean_interval(values, seed=11)
    assert len(means) == DRAWS
    np.testing.assert_allclose([interval.low, interval.high], np.percentile(means, [2.5, 97.5]), rtol=1e-12)
    assert interval.low < np.mean(list(values.values())) < interval.high


def test_one_person_or_people_alike_give_no_spread():
    one = mean_interval(_scans({"000": [1.0, 2.0, 3.0]}), seed=0)
    assert (one.low, one.high) == (2.0, 2.0)
    alike = mean_interval(_scans({"000": [1.0, 3.0], "001": [2.0, 2.0], "002": [0.0, 4.0]}), seed=0)
    assert np.isclose(alike.low, 2.0) and np.isclose(alike.high, 2.0)
    assert mean_interval({}, seed=0) is None


def test_pairing_cancels_what_the_people_share():
    """People differ by millimetres; one method is 0.1 mm better on every scan: the paired
    difference is significant although each method's own interval spans the other's mean."""
    rng = np.random.default_rng(0)
    person_effect = {f"{p:03d}": rng.normal(0.0, 2.0) for p in range(6)}
    scans = {f"{p}/e{i}": effect for p, effect in person_effect.items() for i in range(3)}
    better = {scan: 1.0 + effect for scan, effect in scans.items()}
    worse = {scan: value + 0.1 + rng.normal(0.0, 0.01) for scan, value in better.items()}
    own = mean_interval(better, seed=1)
    assert own.low < np.mean(list(worse.values())) < own.high
    difference = difference_interval(better, worse, seed=1)
    assert difference.excludes_zero() and -0.12 < difference.low <= difference.high < -0.08


def test_the_difference_uses_only_the_scans_both_fitted():
    a = {"000/a": 1.0, "000/b": 5.0, "001/a": 1.0}
    b = {"000/a": 2.0, "001/a": 2.0}
    difference = difference_interval(a, b, seed=0)
    assert (difference.low, difference.high) == (-1.0, -1.0)
    assert difference_interval(a, {"002/a": 1.0}, seed=0) is None
