"""Targets, greedy matching and pooled recall on hand-made errors."""
from __future__ import annotations

import numpy as np
import pytest

from cir.eval.matching import match_counts
from cir.eval.recall import TargetErrors, recall_tables
from cir.eval.settings import EvalSettings
from cir.eval.targets import Target, targets_from_gt, top_estimates, valid_gt_mask


def _e(rows):
    """(E, G) errors -> (E, G, 1)."""
    return np.asarray(rows, dtype=np.float64)[:, :, None]


def test_strict_less_than_threshold():
    th = np.array([0.1, 0.2, 0.3])
    counts = match_counts(_e([[0.2]]), np.array([True]), th)
    assert counts.tolist() == [[0, 0, 1]]  # 0.2 is not < 0.2


def test_best_scoring_estimate_takes_its_closest_gt():
    # Estimate 0 (best score) fits both GTs, GT 1 best; estimate 1 then only has GT 0 left.
    errors = _e([[0.15, 0.05], [0.12, 0.08]])
    assert match_counts(errors, np.array([True, True]), np.array([0.1, 0.2])).tolist() == [[1, 2]]
    # In the other score order estimate 1 takes GT 1, and estimate 0 gets GT 0 only at 0.2.
    assert match_counts(errors[::-1], np.array([True, True]), np.array([0.1, 0.2])).tolist() == [[1, 2]]
    # Greedy, not optimal: estimate 0 takes GT 0, its closest, though estimate 1 fits nothing else.
    assert match_counts(_e([[0.05, 0.06], [0.07, 0.9]]), np.array([True, True]), np.array([0.1])).tolist() == [[1]]
    assert match_counts(_e([[0.05, 0.04], [0.07, 0.9]]), np.array([True, True]), np.array([0.1])).tolist() == [[2]]


def test_each_gt_matched_once_and_ties_go_to_the_first():
    errors = _e([[0.05, 0.05], [0.05, 0.05], [0.05, 0.05]])
    assert match_counts(errors, np.array([True, True]), np.array([0.1])).tolist() == [[2]]
    # With GT 0 invalid, the first estimate takes GT 1 and the others nothing.
    assert match_counts(errors, np.array([False, True]), np.array([0.1])).tolist() == [[1]]


def test_invalid_gt_is_not_counted_even_when_matched_best():
    # The estimate matches only an invalid GT: not a true positive, and it is not consumed.
    errors = _e([[0.01, 0.5]])
    assert match_counts(errors, np.array([False, True]), np.array([0.1, 0.6])).tolist() == [[0, 1]]


def test_vsd_settings_are_matched_independently():
    errors = np.array([[[0.1, 0.4]]])  # one estimate, one GT, two taus
    assert match_counts(errors, np.array([True]), np.array([0.2, 0.5])).tolist() == [[1, 1], [0, 1]]


def test_valid_gt_mask_most_visible_first():
    objs = [1, 1, 2, 1]
    visib = [0.3, 0.9, 0.5, 0.3]
    assert valid_gt_mask(objs, visib, {1: 2}).tolist() == [True, True, False, False]  # ties keep order
    assert valid_gt_mask(objs, visib, {1: 1, 2: 1}).tolist() == [False, True, True, False]
    assert valid_gt_mask(objs, visib, {1: 5}, visib_gt_min=0.3).tolist() == [True, True, False, True]


def test_targets_from_gt_use_visibility_floor():
    targets = targets_from_gt([(1, 0, [1, 1, 2], [0.5, 0.09, 0.1]), (1, 1, [3], [0.0])])
    assert targets == [Target(1, 0, 1, 1), Target(1, 0, 2, 1)]


def test_top_estimates_stable_descending():
    assert top_estimates([0.5, 0.9, 0.5, 0.1], 3) == [1, 0, 2]
    assert top_estimates([0.5], 0) == []


def _settings():
    return EvalSettings(metrics=("mssd",), mssd_thresholds=(0.1, 0.2))


def test_recall_is_pooled_over_instances_and_split_by_object():
    groups = [
        TargetErrors(1, 0, 1, np.array([True, True]), {"mssd": _e([[0.05, 0.9], [0.9, 0.15]])}),
        TargetErrors(1, 1, 2, np.array([True]), {"mssd": np.zeros((0, 1, 1))}),  # no estimate
        TargetErrors(1, 2, 2, np.array([True]), {"mssd": _e([[0.01]])}),
    ]
    table = recall_tables(groups, _settings())["mssd"]
    assert table.targets == 4
    assert table.recall.tolist() == [[2 / 4, 3 / 4]]
    assert table.obj_recall[1].tolist() == [[0.5, 1.0]]
    assert table.obj_recall[2].tolist() == [[0.5, 0.5]]
    assert table.average_recall == pytest.approx(0.625)


def test_wrong_error_shape_is_reported():
    groups = [TargetErrors(1, 0, 1, np.array([True, True]), {"mssd": _e([[0.05]])})]
    with pytest.raises(ValueError, match="scene 1, image 0, object 1"):
        recall_tables(groups, _settings())


def test_settings_are_the_bop19_ones():
    s = EvalSettings()
    assert len(s.vsd_taus) == 10 and len(s.vsd_thresholds) == 10
    assert s.mspd_thresholds == (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0)
    assert s.mssd_thresholds[0] == 0.05 and s.mssd_thresholds[-1] == 0.5
    assert s.vsd_delta == 15.0 and s.visib_gt_min == -1.0
    with pytest.raises(ValueError, match="metrics"):
        EvalSettings(metrics=("add",))


def _greedy_reference(errors, valid, th):
    """The rule read literally, one threshold at a time."""
    matched = set()
    for e in range(errors.shape[0]):
        best_gt, best_err = -1, th
        for g in range(errors.shape[1]):
            if valid[g] and g not in matched and errors[e, g] < best_err:
                best_gt, best_err = g, errors[e, g]
        if best_gt >= 0:
            matched.add(best_gt)
    return len(matched)


def test_vectorised_matching_equals_the_literal_rule():
    from hypothesis import given, settings, strategies as st

    values = st.sampled_from([0.05, 0.1, 0.15, 0.2, 0.3, np.inf])  # few values: many ties

    @settings(max_examples=200, deadline=None)
    @given(st.integers(0, 4), st.integers(1, 4), st.data())
    def check(E, G, data):
        errors = np.array(data.draw(st.lists(st.lists(values, min_size=G, max_size=G), min_size=E, max_size=E)),
                          dtype=np.float64).reshape(E, G)
        valid = np.array(data.draw(st.lists(st.booleans(), min_size=G, max_size=G)))
        ths = np.array([0.1, 0.15, 0.25])
        got = match_counts(errors[:, :, None], valid, ths)[0]
        assert got.tolist() == [_greedy_reference(errors, valid, th) for th in ths]

    check()
