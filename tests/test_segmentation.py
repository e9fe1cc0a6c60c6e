"""Segmentation metrics on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from tvirl.eval.segmentation import (
    BoundaryScores,
    aggregate_boundary_scores,
    boundaries_from_flags,
    boundaries_by_transition,
    boundaries_from_labels,
    boundary_offsets,
    boundary_scores,
    boundary_scores_many,
    cluster_options,
    cluster_segments,
    cluster_scores,
    labels_from_boundaries,
    segments_from_boundaries,
)


def test_hand_computed_example():
    s = boundary_scores([10, 21, 40], [11, 30, 40], tolerance=2)
    assert (s.tp, s.fp, s.fn) == (2, 1, 1)
    assert s.precision == pytest.approx(2 / 3)
    assert s.recall == pytest.approx(2 / 3)
    assert s.f1 == pytest.approx(2 / 3)


def test_tolerance_is_inclusive():
    assert boundary_scores([12], [10], tolerance=2).tp == 1
    assert boundary_scores([13], [10], tolerance=2).tp == 0
    assert boundary_scores([10], [10], tolerance=0).tp == 1
    assert boundary_scores([11], [10], tolerance=0).tp == 0


def test_matching_is_one_to_one():
    s = boundary_scores([10, 11, 12], [11], tolerance=2)
    assert (s.tp, s.fp, s.fn) == (1, 2, 0)
    s = boundary_scores([11], [10, 12], tolerance=2)
    assert (s.tp, s.fp, s.fn) == (1, 0, 1)


def test_matching_is_maximal_where_greedy_is_not():
    # nearest-first greedy pairs 5-6 (distance 1) and then cannot match 8 or 3
    s = boundary_scores([5, 8], [3, 6], tolerance=2)
    assert (s.tp, s.fp, s.fn) == (2, 0, 0)


def test_trajectory_start_is_never_a_boundary():
    s = boundary_scores([0, 5], [0, 5], tolerance=2)
    assert (s.tp, s.fp, s.fn) == (1, 0, 0)
    s = boundary_scores([1], [0], tolerance=2)  # 0 is dropped before matching
    assert (s.tp, s.fp, s.fn) == (0, 1, 0)


def test_empty_cases():
    none_predicted = boundary_scores([], [5, 9])
    assert (none_predicted.precision, none_predicted.recall, none_predicted.f1) == (1.0, 0.0, 0.0)
    nothing_to_find = boundary_scores([5], [])
    assert (nothing_to_find.precision, nothing_to_find.recall, nothing_to_find.f1) == (
        0.0,
        1.0,
        0.0,
    )
    both_empty = boundary_scores(np.array([], dtype=int), None)
    assert (both_empty.precision, both_empty.recall, both_empty.f1) == (1.0, 1.0, 1.0)


def test_bad_boundaries_are_errors():
    with pytest.raises(ValueError, match="outside a trajectory of 20 steps"):
        boundary_scores([5, 20], [5], length=20)
    with pytest.raises(ValueError, match="integer step indices"):
        boundary_scores([5.5], [5])
    with pytest.raises(ValueError, match=">= 0"):
        boundary_scores([-1], [5])
    with pytest.raises(ValueError, match="tolerance"):
        boundary_scores([1], [1], tolerance=-1)


def test_micro_average_sums_counts():
    a = boundary_scores([10, 21, 40], [11, 30, 40])  # tp 2, fp 1, fn 1
    b = boundary_scores([5], [])  # tp 0, fp 1, fn 0
    total = aggregate_boundary_scores([a, b])
    assert (total.tp, total.fp, total.fn) == (2, 2, 1)
    assert total.precision == pytest.approx(0.5)
    assert total.recall == pytest.approx(2 / 3)
    assert total.f1 == pytest.approx(4 / 7)
    # the macro average of the two F1s would be (2/3 + 0) / 2 = 1/3
    assert aggregate_boundary_scores([]).f1 == 1.0
    assert total.as_dict()["f1"] == pytest.approx(4 / 7)


def test_segments_and_labels_from_boundaries():
    assert segments_from_boundaries([3, 7], 10) == [(0, 3), (3, 7), (7, 10)]
    assert segments_from_boundaries([], 4) == [(0, 4)]
    assert segments_from_boundaries([0, 2], 4) == [(0, 2), (2, 4)]
    np.testing.assert_array_equal(
        labels_from_boundaries([3, 7], 10), [0, 0, 0, 1, 1, 1, 1, 2, 2, 2]
    )
    np.testing.assert_array_equal(
        labels_from_boundaries([2], 4, segment_labels=[5, 1]), [5, 5, 1, 1]
    )
    with pytest.raises(ValueError, match="2 segments but 3 segment labels"):
        labels_from_boundaries([2], 4, segment_labels=[0, 1, 2])
    labels = np.array([4, 4, 1, 1, 1, 4, 2])
    np.testing.assert_array_equal(boundaries_from_labels(labels), [2, 5, 6])
    flags = np.array([True, False, True, False, False, True, True])
    np.testing.assert_array_equal(boundaries_from_flags(flags), [2, 5, 6])


def test_cluster_scores_are_invariant_to_relabelling():
    true = np.array([0, 0, 1, 1, 1, 2, 2, 0])
    relabelled = np.array([2, 2, 0, 0, 0, 1, 1, 2])
    s = cluster_scores(relabelled, true)
    assert s.nmi == pytest.approx(1.0) and s.ari == pytest.approx(1.0)
    # per-trajectory lists are concatenated
    s = cluster_scores([relabelled[:3], relabelled[3:]], [true[:3], true[3:]])
    assert s.nmi == pytest.approx(1.0)
    # one cluster for everything carries no information
    assert cluster_scores(np.zeros(8, dtype=int), true).nmi == pytest.approx(0.0)
    assert cluster_scores(np.zeros(8, dtype=int), true).as_dict()["ari"] == pytest.approx(0.0)


def test_cluster_scores_of_independent_labels_are_near_zero():
    rng = np.random.default_rng(0)
    s = cluster_scores(rng.integers(0, 4, 5000), rng.integers(0, 4, 5000))
    assert s.nmi < 0.01 and abs(s.ari) < 0.01


def test_cluster_scores_errors():
    with pytest.raises(ValueError, match="3 predicted labels but 2 true labels"):
        cluster_scores([0, 1, 2], [0, 1])
    with pytest.raises(ValueError, match="at least one"):
        cluster_scores([], [])


def test_cluster_options_recovers_separated_skills():
    rng = np.random.default_rng(1)
    centres = rng.normal(scale=10.0, size=(3, 16))
    true = rng.integers(0, 3, 60)
    z = centres[true] + rng.normal(scale=0.1, size=(60, 16))
    pred = cluster_options(z, n_clusters=3, seed=0)
    assert pred.shape == (60,)
    assert cluster_scores(pred, true).ari == pytest.approx(1.0)
    np.testing.assert_array_equal(pred, cluster_options(z, n_clusters=3, seed=0))
    with pytest.raises(ValueError, match="n_clusters must be in"):
        cluster_options(z[:2], n_clusters=3)
    with pytest.raises(ValueError, match="expected"):
        cluster_options(z[0], n_clusters=1)


def test_segment_clusters_to_step_labels_end_to_end():
    # two trajectories, segments labelled by cluster id, scored per step against truth
    true_steps = [np.array([0, 0, 0, 1, 1, 2, 2, 2]), np.array([1, 1, 1, 0, 0, 0])]
    pred_bounds = [np.array([3, 5]), np.array([3])]
    seg_clusters = [np.array([7, 8, 9]), np.array([8, 7])]
    pred_steps = [
        labels_from_boundaries(b, len(t), c)
        for b, c, t in zip(pred_bounds, seg_clusters, true_steps)
    ]
    assert cluster_scores(pred_steps, true_steps).nmi == pytest.approx(1.0)
    scores = [
        boundary_scores(b, boundaries_from_labels(t), length=len(t))
        for b, t in zip(pred_bounds, true_steps)
    ]
    assert aggregate_boundary_scores(scores) == BoundaryScores(tp=3, fp=0, fn=0)


def test_boundary_scores_many_micro_averages():
    total = boundary_scores_many([[10, 21, 40], [5]], [[11, 30, 40], []], lengths=[50, 10])
    assert total == BoundaryScores(tp=2, fp=2, fn=1)
    with pytest.raises(ValueError, match="2 predicted but 1 true"):
        boundary_scores_many([[1], [2]], [[1]])
    with pytest.raises(ValueError, match="outside a trajectory of 10 steps"):
        boundary_scores_many([[12]], [[3]], lengths=[10])


def test_cluster_segments_labels_steps_with_shared_clusters():
    # two trajectories, three segments in all; codes of segments 0 and 2 coincide
    codes = [np.array([[0.0, 0.0], [10.0, 10.0]]), np.array([[0.1, 0.0]])]
    labels = cluster_segments([[3], []], codes, lengths=[5, 4], n_clusters=2, seed=0)
    assert [len(x) for x in labels] == [5, 4]
    a, b = labels[0][0], labels[0][3]
    assert a != b
    np.testing.assert_array_equal(labels[0], [a, a, a, b, b])
    np.testing.assert_array_equal(labels[1], [a] * 4)
    with pytest.raises(ValueError, match="one of each per trajectory"):
        cluster_segments([[3]], codes, lengths=[5, 4], n_clusters=2)


def test_boundary_offsets_are_signed_and_nearest():
    pred = [[12, 30, 52], [], [5]]
    true = [[10, 31, 50], [7], [4, 20]]
    offsets = boundary_offsets(pred, true)
    assert offsets.tolist() == [2, -1, 2, 1, -15]  # the empty prediction adds nothing
    assert boundary_offsets([[]], [[3]]).size == 0
    with pytest.raises(ValueError, match="2 predicted but 1 true"):
        boundary_offsets([[1], [2]], [[1]])


def test_boundaries_by_transition_names_the_phase_a_model_merges_or_cuts():
    """Two demos of skills 0 -> 1 -> 2 (steps 0-9, 10-21, 22-33): the 1 -> 2 start is found 7 steps
    late (at 29, in skill 2), and one demo's skill 0 is cut at 4."""
    ids = np.repeat([0, 1, 2], [10, 12, 12])
    true = [boundaries_from_labels(ids)] * 2
    pred = [[4, 10, 29], [11, 29]]
    report = boundaries_by_transition(pred, true, [ids, ids], tolerance=2, names=["reach", "grasp", "lift"])
    t = report["transitions"]
    assert t["reach -> grasp"] == {"count": 2, "found": 1.0, "median_offset": 0.5}
    assert t["grasp -> lift"] == {"count": 2, "found": 0.0, "median_offset": 7.0}
    assert report["false_starts"] == {"reach": 1, "lift": 2}  # 4 (in reach) and both 29s (in lift)
    # the counts agree with the boundary F1's: tp 2, fp 3, fn 2
    scores = boundary_scores_many(pred, true, 2)
    assert (scores.tp, scores.fp, scores.fn) == (2, 3, 2)
    assert boundaries_by_transition([[]], [true[0]], [ids])["transitions"]["0 -> 1"] == {
        "count": 1, "found": 0.0, "median_offset": None}  # no names: ids; nothing predicted
    with pytest.raises(ValueError, match="one of each per trajectory"):
        boundaries_by_transition(pred, true, [ids])
