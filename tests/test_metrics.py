"""Scores of answers along grasps, against hand computation."""

import numpy as np
import pytest

from hbm import metrics


def test_scores_by_hand():
    p = np.array([[0.7, 0.2, 0.1], [0.1, 0.3, 0.6], [0.5, 0.4, 0.1], [0.2, 0.2, 0.6]])
    y = np.array([0, 1, 0, 2])
    assert metrics.accuracy(p, y) == pytest.approx(0.75)
    assert metrics.log_loss(p, y) == pytest.approx(-np.mean(np.log([0.7, 0.3, 0.5, 0.6])))
    brier = np.mean([(0.3**2 + 0.2**2 + 0.1**2), (0.1**2 + 0.7**2 + 0.6**2), (0.5**2 + 0.4**2 + 0.1**2),
                     (0.2**2 + 0.2**2 + 0.4**2)])
    assert metrics.brier(p, y) == pytest.approx(brier)
    # confidences 0.7, 0.6, 0.5, 0.6 -> bins (0.6,0.7], (0.5,0.6], (0.4,0.5], (0.5,0.6]
    r = metrics.reliability(p, y, bins=10)
    assert sum(r["count"]) == 4 and r["count"][6] == 1 and r["count"][5] == 2 and r["count"][4] == 1
    # bin 6: conf 0.7, hit 1; bin 5: conf 0.6 (x2), hits 0 and 1; bin 4: conf 0.5, hit 1
    want = (1 * abs(1 - 0.7) + 2 * abs(0.5 - 0.6) + 1 * abs(1 - 0.5)) / 4
    assert metrics.ece(p, y) == pytest.approx(want)


def test_answer_after_last_sample_is_used():
    p = np.zeros((2, 3, 2))
    p[:, :, 0] = [[0.9, 0.2, 0.1], [0.4, 0.6, 0.8]]
    p[:, :, 1] = 1 - p[:, :, 0]
    assert metrics.accuracy(p, np.array([1, 0])) == 1.0


def test_time_to_decision_passes_and_stays():
    top = np.array([[0.5, 0.95, 0.5, 0.92, 0.97],   # settles at index 3
                    [0.95, 0.96, 0.97, 0.98, 0.99],  # from the start
                    [0.5, 0.6, 0.95, 0.95, 0.8]])    # never stays
    p = np.stack([top, 1 - top], axis=-1)
    t = np.tile(np.arange(5) / 30.0, (3, 1))
    d = metrics.decision_times(p, t, 0.9)
    assert d[0] == pytest.approx(3 / 30) and d[1] == 0.0 and np.isnan(d[2])
    s = metrics.time_to_decision(p, t, 0.9)
    assert s["decided"] == pytest.approx(2 / 3) and s["median_s"] == pytest.approx(1.5 / 30)
    none = metrics.time_to_decision(np.full((2, 5, 2), 0.5), t[:2], 0.9)
    assert none["median_s"] is None and none["decided"] == 0.0


def test_a_switch_between_confident_answers_restarts_the_decision_clock():
    # class 0 at 0.95, then class 1 at 0.95 from index 2: the decision (1) is made at index 2
    p0 = np.array([[0.95, 0.95, 0.05, 0.05, 0.05],   # switches 0 -> 1 at index 2
                   [0.95, 0.95, 0.95, 0.95, 0.95],   # 0 from the start
                   [0.05, 0.05, 0.05, 0.05, 0.95]])  # settles on 0 at the last sample only
    p = np.stack([p0, 1 - p0], axis=-1)
    t = np.tile(np.arange(5) / 30.0, (3, 1))
    d, cls = metrics.decisions(p, t, 0.9)
    np.testing.assert_allclose(d, [2 / 30, 0.0, 4 / 30])
    np.testing.assert_array_equal(cls, [1, 0, 0])
    truth = np.array([1, 1, 0])  # the second trial settles on the wrong class
    s = metrics.time_to_decision(p, t, 0.9, truth)
    assert s["decided"] == 1.0 and s["correct_fraction"] == pytest.approx(2 / 3)
    assert s["correct_median_s"] == pytest.approx(3 / 30)  # median of 2/30 and 4/30
    none = metrics.time_to_decision(np.full((2, 5, 2), 0.5), t[:2], 0.9, np.array([0, 1]))
    assert none["correct_median_s"] is None and none["correct_fraction"] == 0.0


def test_marginals_of_joint_answers(rng):
    from hbm.pipeline import at_fraction, marginal

    p = rng.dirichlet(np.ones(24), size=(6, 4)).reshape(6, 4, 4, 2, 3)
    targets = ["a", "b", "c"]
    np.testing.assert_allclose(marginal(p, targets, "a"), p.sum((-1, -2)))
    np.testing.assert_allclose(marginal(p, targets, "b"), p.sum((-1, -3)))
    np.testing.assert_allclose(marginal(p, targets, "c"), p.sum((-2, -3)))
    mask = np.ones((6, 4), bool)
    mask[2, 2:] = False  # a shorter grasp: its final answer is at its last valid sample
    fin = at_fraction(marginal(p, targets, "a"), mask, 1.0)
    np.testing.assert_allclose(fin[2], p[2, 1].sum((-1, -2)))
    np.testing.assert_allclose(fin[0], p[0, 3].sum((-1, -2)))
    np.testing.assert_allclose(at_fraction(p[..., 0, 0], mask, 0.5)[0], p[0, 1, :, 0, 0])



def test_answer_at_a_fraction_of_the_valid_samples_by_brute_force(rng):
    # masks with gaps, a grasp without valid samples (its last answer), every fraction of the scores
    from hbm.pipeline import FRACTIONS, at_fraction

    p = rng.random((40, 9, 3))
    mask = rng.random((40, 9)) < 0.6
    mask[3] = False
    mask[4] = True
    for f in list(FRACTIONS) + list(np.linspace(0.05, 1.0, 20)) + [1e-9]:
        want = np.empty((40, 3))
        for i in range(40):
            valid = np.flatnonzero(mask[i])
            want[i] = p[i, -1] if valid.size == 0 else p[i, valid[max(int(np.ceil(f * valid.size)) - 1, 0)]]
        np.testing.assert_array_equal(at_fraction(p, mask, f), want)

def test_bad_answers_are_named():
    with pytest.raises(ValueError, match="trial 1"):
        metrics.accuracy(np.array([[0.5, 0.5], [np.nan, 0.5]]), np.array([0, 1]))
    with pytest.raises(ValueError, match="true codes"):
        metrics.log_loss(np.array([[0.5, 0.5]]), np.array([2]))


def test_cluster_bootstrap_is_reproducible_and_resamples_subjects():
    subjects = np.array(["a"] * 3 + ["b"] * 2 + ["c"] * 4)
    one = list(metrics.cluster_bootstrap(subjects, np.random.default_rng(1), 20))
    two = list(metrics.cluster_bootstrap(subjects, np.random.default_rng(1), 20))
    assert all(np.array_equal(x, y) for x, y in zip(one, two))
    sizes = {len(ix) for ix in one}
    assert len(sizes) > 1  # subjects of different sizes were drawn
    groups = {"a": {0, 1, 2}, "b": {3, 4}, "c": {5, 6, 7, 8}}
    for ix in one:  # each drawn subject comes with all its trials, once per draw: no second stage
        counts = np.bincount(ix, minlength=9)
        for g in groups.values():
            assert len({counts[i] for i in g}) == 1
    lo, hi = metrics.interval(lambda ix: float(np.mean(ix)), subjects, np.random.default_rng(2), 200)
    assert 0 <= lo <= hi <= 8


def test_bootstrap_scores_equal_each_score_on_its_resample():
    """The vectorised resamples are :func:`cluster_bootstrap`'s (same draws, rng left where it
    leaves it) and their scores those of the functions on the resampled trials: subjects of
    unequal sizes, unsorted and interleaved, empty and one-trial bins, a confidently wrong answer."""
    rng = np.random.default_rng(7)
    subjects = rng.choice(np.array(["s3", "s1", "s10", "s2"]), 37, p=[0.1, 0.4, 0.3, 0.2])
    p = rng.dirichlet(np.full(3, 0.4), 37)
    p[0] = [1.0, 0.0, 0.0]
    truth = rng.integers(0, 3, 37)
    truth[0] = 2
    r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
    boot = list(metrics.cluster_bootstrap(subjects, r1, 60))
    counts = metrics.cluster_counts(subjects, r2, 60)
    assert r1.integers(2**62) == r2.integers(2**62)
    names = sorted(set(subjects.tolist()))
    for ix, c in zip(boot, counts):
        assert np.array_equal(c, [np.sum(subjects[ix] == n) // np.sum(subjects == n) for n in names])
    for bins in (10, 4):
        got = metrics.bootstrap_scores(p, truth, subjects, counts, bins)
        for name, f in (("accuracy", metrics.accuracy), ("log_loss", metrics.log_loss)):
            np.testing.assert_allclose(got[name], [f(p[ix], truth[ix]) for ix in boot], rtol=1e-12, atol=0)
        for name, f in (("ece", metrics.ece), ("ece_debiased", metrics.ece_debiased)):
            np.testing.assert_allclose(got[name], [f(p[ix], truth[ix], bins) for ix in boot], rtol=1e-10, atol=1e-13)
    with pytest.raises(ValueError, match="subjects"):
        metrics.bootstrap_scores(p, truth, subjects[1:], counts)
    with pytest.raises(ValueError, match="counts must be"):
        metrics.bootstrap_scores(p, truth, subjects, counts[:, 1:])
    with pytest.raises(ValueError, match="trial 2"):
        q = p.copy()
        q[2, 0] = np.nan
        metrics.bootstrap_scores(q, truth, subjects, counts)


def _calibrated(rng, n, k=4, shift=0.0):
    """Answers whose top class is right with probability (confidence - shift)."""
    p = rng.dirichlet(np.full(k, 0.7), n)
    top = p.argmax(-1)
    right = rng.random(n) < np.clip(p.max(-1) - shift, 0, 1)
    other = (top + rng.integers(1, k, n)) % k
    return p, np.where(right, top, other)


def test_debiased_ece_removes_the_binning_bias():
    """Calibrated answers: the plain ECE is biased upwards on 200 trials, the debiased one is
    near zero; answers 0.2 overconfident: the debiased estimate finds the 0.2."""
    rng = np.random.default_rng(5)
    plain, debiased = [], []
    for _ in range(40):
        p, y = _calibrated(rng, 200)
        plain.append(metrics.ece(p, y))
        debiased.append(metrics.ece_debiased(p, y))
    assert np.mean(plain) > 0.04 and np.mean(debiased) < 0.6 * np.mean(plain), (np.mean(plain), np.mean(debiased))
    p, y = _calibrated(rng, 4000, shift=0.2)
    conf = p.max(-1)
    want = np.sqrt(np.mean(np.minimum(conf, 0.2) ** 2))  # per-trial gap conf - max(conf - 0.2, 0)
    assert metrics.ece_debiased(p, y) == pytest.approx(want, abs=0.02)
