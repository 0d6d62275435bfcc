"""The paired bootstrap of two runs' AR on the same targets."""
from __future__ import annotations

import numpy as np
import pytest

from cir.eval import paired_difference


def _targets(found, instances=None):
    instances = instances or [1] * len(found)
    return [{"scene_id": 1, "im_id": i // 5, "obj_id": i % 5 + 1, "instances": n, "found": f}
            for i, (f, n) in enumerate(zip(found, instances))]


def test_a_run_against_itself_differs_by_nothing():
    a = _targets(np.linspace(0, 1, 40))
    d = paired_difference(a, a)
    assert d.difference == d.low == d.high == 0.0 and d.b_better == 0.0
    assert d.targets == d.instances == 40 and d.ar_a == d.ar_b == pytest.approx(0.5)


def test_a_gain_on_every_target_is_certain_and_a_gain_on_one_is_not():
    rng = np.random.default_rng(3)
    base = rng.uniform(0, 0.8, 50)
    d = paired_difference(_targets(base), _targets(base + 0.1))
    assert d.difference == pytest.approx(0.1) and d.low == pytest.approx(0.1) and d.high == pytest.approx(0.1)
    assert d.b_better == 1.0
    one = base.copy()
    one[7] += 1.0 - one[7]  # the same total gain as ~0.2 on one target of fifty: within the spread
    d = paired_difference(_targets(base), _targets(one))
    assert d.difference > 0 and d.low <= 0 < d.high and d.b_better < 1.0


def test_the_interval_follows_the_spread_of_the_paired_differences():
    # differences of +-0.5 on each of 100 targets, mean 0: the interval is about +-1.96 * 0.5 / sqrt(100)
    rng = np.random.default_rng(0)
    a = rng.uniform(0.3, 0.7, 100)
    sign = np.where(np.arange(100) % 2 == 0, 0.25, -0.25)
    d = paired_difference(_targets(a - sign), _targets(a + sign), resamples=20000)
    assert d.difference == pytest.approx(0.0, abs=1e-12)
    assert d.high == pytest.approx(0.098, abs=0.01) and d.low == pytest.approx(-0.098, abs=0.01)
    assert 0.4 < d.b_better < 0.6
    # instances weigh the targets: AR is the sum found over the sum to find
    d = paired_difference(_targets([1.0, 0.0], [1, 3]), _targets([0.0, 3.0], [1, 3]))
    assert (d.ar_a, d.ar_b, d.instances) == (0.25, 0.75, 4)


def test_the_same_seed_gives_the_same_interval():
    a, b = _targets(np.linspace(0, 1, 30)), _targets(np.linspace(0, 1, 30)[::-1] ** 2)
    assert paired_difference(a, b, seed=4) == paired_difference(a, b, seed=4)


def test_runs_on_other_targets_or_bad_rows_are_errors_that_name_them():
    a = _targets([0.5, 0.5, 1.0])
    with pytest.raises(ValueError, match=r"different targets \(1 only in a, e.g. \[\(1, 0, 3\)\]; 0 only in b"):
        paired_difference(a, a[:2])
    with pytest.raises(ValueError, match="different instance counts"):
        paired_difference(a, _targets([0.5, 0.5, 1.0], [1, 2, 1]))
    with pytest.raises(ValueError, match=r"names target \(1, 0, 1\) .* twice"):
        paired_difference(a + a[:1], a)
    with pytest.raises(ValueError, match=r"b\[1\] .*found=1.5 of 1 instances"):
        paired_difference(a, _targets([0.5, 1.5, 1.0]))
    with pytest.raises(ValueError, match=r"b\[0\] lacks \['found'\]"):
        paired_difference(a, [{k: v for k, v in r.items() if k != "found"} for r in a])
    with pytest.raises(ValueError, match="resamples must be an int >= 100"):
        paired_difference(a, a, resamples=10)
    with pytest.raises(ValueError, match="no instance to find"):
        paired_difference(_targets([0.0], [0]), _targets([0.0], [0]))
