"""Persistent-state convergence diagnostics (inference/diagnostics.py) on synthetic draws."""

import json

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from inference.diagnostics import _chain_ess, persistent_diagnostics, persistent_states
from inference.segmentation import mean_dwell, normalised_hamming, overlap

C, M, N, T = 4, 150, 2, 120
MIN_RUN = 5


def _segmentation(rng, num_states=4, run=20):
    """z[N, T] of runs of `run` frames cycling through states 0..num_states-1."""
    blocks = np.arange(N * T // run) % num_states
    if rng is not None:
        blocks = rng.permutation(blocks)
    return np.repeat(blocks, run).reshape(N, T)


def _draws(z, num_chains=C, num_draws=M):
    return np.broadcast_to(z, (num_chains, num_draws, *z.shape)).copy()


def _flip(rng, draws, per_draw=2, num_labels=6):
    """Each draw: `per_draw` random frames set to random labels (independent across draws)."""
    out = draws.copy()
    flat = out.reshape(-1, N * T)
    for d in range(flat.shape[0]):
        frames = rng.choice(N * T, size=per_draw, replace=False)
        flat[d, frames] = rng.integers(num_labels, size=per_draw)
    return out


def _all_stats(summary):
    return [summary["H_P"], summary["K_P"], *summary["jaccard"].values()]


MASK = np.ones((N, T), bool)


# --- the persistence rule --------------------------------------------------------------------

def test_persistent_states_hand_made():
    z = np.zeros((2, 200), np.int32)
    z[0, 100:140] = np.tile([1, 2], 20)  # runs of one frame: 5% of the frames each
    z[0, 140:] = 3
    z[1, :198] = 4
    z[1, 198:] = 5  # one run of 2 frames: 0.5% of the frames
    mask = np.ones(z.shape, bool)
    np.testing.assert_array_equal(persistent_states(z, mask, min_mean_run=2), [0, 3, 4])
    # boundaries are inclusive: mean run 2 >= 2 and share 0.005 >= 0.005
    np.testing.assert_array_equal(persistent_states(z, mask, min_mean_run=2, min_share=0.005),
                                  [0, 3, 4, 5])
    np.testing.assert_array_equal(persistent_states(z, mask, min_mean_run=1, min_share=0.005),
                                  [0, 1, 2, 3, 4, 5])


def test_persistent_states_matches_pipeline_rule():
    rng = np.random.default_rng(1)
    for _ in range(20):
        z = np.repeat(rng.integers(0, 6, size=(3, 40)), rng.integers(1, 6), axis=1)
        mask = rng.random(z.shape) > 0.2
        z[~mask] = rng.integers(0, 9, size=(~mask).sum())  # imputed ids, some never observed
        num_ids = int(z.max()) + 1
        dwell = mean_dwell(z, mask, num_ids)
        share = np.bincount(z[mask], minlength=num_ids) / max(int(mask.sum()), 1)
        for min_run in (1.0, 2.5, 4.0):
            expected = np.flatnonzero((dwell >= min_run) & (share >= 0.01))
            np.testing.assert_array_equal(persistent_states(z, mask, min_mean_run=min_run),
                                          expected)


def test_persistent_states_mask_respected():
    z = np.zeros((1, 40), np.int32)
    z[0, 20:] = 1
    z[0, 8:12] = 7  # masked: never counted
    z[0, 30:] = 9
    mask = np.ones(z.shape, bool)
    mask[0, 8:12] = False
    mask[0, 30:] = False
    # state 0: 16 observed frames in one run (the dropout does not split it); state 1: 10
    np.testing.assert_array_equal(persistent_states(z, mask, min_mean_run=16), [0])
    np.testing.assert_array_equal(persistent_states(z, mask, min_mean_run=10), [0, 1])


# --- diagnostics: known answers --------------------------------------------------------------

def test_identical_chains_are_converged_constant():
    z = _segmentation(np.random.default_rng(0))
    res = persistent_diagnostics(_draws(z), MASK, min_mean_run=MIN_RUN)
    s = res.summary
    assert s["reference"]["persistent_states"] == [0, 1, 2, 3]
    for stat in _all_stats(s):
        assert stat["constant"] and not stat["stuck"] and stat["converged"]
        assert stat["rhat"] == 1.0 and stat["ess_bulk"] == stat["ess_tail"] == C * M
    assert s["H_P"]["mean"] == 0.0 and s["K_P"]["mean"] == 4.0
    np.testing.assert_array_equal(res.draws["jaccard"], 1.0)
    assert s["co_assignment_agreement"] == 1.0 and s["co_assignment_within_0.05"] == 1.0
    assert s["converged"]


def test_permuted_labellings_are_one_segmentation():
    rng = np.random.default_rng(1)
    z = _segmentation(rng)
    draws = _draws(z)
    perms = [np.array([5, 9, 2, 0]), np.array([3, 1, 0, 2])]
    draws[2:] = perms[0][draws[2:]]
    for d in range(M):  # chain 3: a fresh labelling at every draw
        draws[3, d] = rng.permutation(10)[:4][z]
    draws[1] = perms[1][draws[1]]
    s = persistent_diagnostics(draws, MASK, min_mean_run=MIN_RUN).summary
    for stat in _all_stats(s):
        assert stat["constant"] and stat["rhat"] == 1.0
    assert s["H_P"]["mean"] == 0.0 and s["K_P"]["mean"] == 4.0
    assert s["co_assignment_agreement"] == 1.0
    assert s["converged"]


def test_noisy_chains_around_one_segmentation_converge():
    rng = np.random.default_rng(2)
    z = _segmentation(rng)
    draws = _flip(rng, _draws(z))
    res = persistent_diagnostics(draws, MASK, min_mean_run=MIN_RUN)
    s = res.summary
    assert s["H_P"]["rhat"] < 1.05 and not s["H_P"]["constant"]
    for stat in _all_stats(s):
        assert stat["rhat"] < 1.05 and stat["ess_bulk"] >= 100
    assert s["co_assignment_agreement"] >= 0.95
    assert s["converged"]
    # Independent draws: each chain's indicator series has an ESS near its length.
    varying = res.co_assignment["pooled_frequency"] % 1 != 0
    assert 0.8 * M < np.median(res.co_assignment["ess"][:, varying]) <= M


def test_chains_in_different_segmentations_do_not_converge():
    rng = np.random.default_rng(3)
    z = _segmentation(rng, num_states=3)
    draws = _draws(z)
    draws[2:][draws[2:] == 1] = 0  # chains 2 and 3 merge states 0 and 1
    draws = _flip(rng, draws)
    s = persistent_diagnostics(draws, MASK, min_mean_run=MIN_RUN).summary
    # Rank-normalised R-hat of two pairs of fully separated chains is about 1.9, not larger.
    assert 1.5 < s["H_P"]["rhat"] < np.inf and not s["H_P"]["stuck"]
    assert s["K_P"]["stuck"] and s["K_P"]["rhat"] == np.inf  # 3 states against 2
    assert s["K_P"]["chain_means"] in ([3.0, 3.0, 2.0, 2.0], [2.0, 2.0, 3.0, 3.0])
    assert s["co_assignment_agreement"] < 0.95 and s["co_assignment_within_0.05"] < 0.95
    assert not s["converged"]


def test_chains_constant_but_apart_are_stuck():
    z = _segmentation(None)
    draws = _draws(z)
    moved = draws[2:, :, 0, :40]
    moved[moved == 0] = 1  # chains 2 and 3 move a block of state 0's frames into state 1
    s = persistent_diagnostics(draws, MASK, min_mean_run=MIN_RUN).summary
    assert s["H_P"]["stuck"] and s["H_P"]["rhat"] == np.inf and not s["H_P"]["constant"]
    assert s["H_P"]["chain_means"][0] == s["H_P"]["chain_means"][1] == 0.0
    assert s["H_P"]["chain_means"][2] > 0.0
    assert s["co_assignment_agreement"] < 0.95
    assert not s["converged"]
    json.dumps(s)


def test_per_draw_values_match_direct_computation():
    rng = np.random.default_rng(5)
    draws = _flip(rng, _draws(_segmentation(rng), num_draws=8), per_draw=15)
    mask = rng.random((N, T)) > 0.1
    res = persistent_diagnostics(draws, mask, min_mean_run=3)
    c, d = res.summary["reference"]["draw"]
    ref = draws[c, d]
    p = persistent_states(ref, mask, min_mean_run=3)
    np.testing.assert_array_equal(res.persistent_states, p)
    in_p = mask & np.isin(ref, p)
    for c in range(C):
        for d in range(0, 8, 3):
            z = draws[c, d]
            conf = overlap(ref[in_p], z[in_p], 10, 10)[p]
            rows, cols = linear_sum_assignment(-conf)
            inter = conf[rows, cols]
            assert res.draws["H_P"][c, d] == pytest.approx(1 - inter.sum() / in_p.sum())
            for r, q, n in zip(rows, cols, inter):
                union = np.sum(mask & ((ref == p[r]) | (z == q)))
                assert res.draws["jaccard"][c, d, r] == pytest.approx(n / union)
            assert res.draws["K_P"][c, d] == len(persistent_states(z, mask, min_mean_run=3))


def test_reference_is_the_medoid_of_pooled_draws():
    rng = np.random.default_rng(6)
    z = _segmentation(rng)
    draws = _flip(rng, _draws(z, num_draws=6), per_draw=10)
    draws[0] = _flip(rng, _draws(_segmentation(rng), 1, 6), per_draw=10)[0]  # chain 0: apart
    res = persistent_diagnostics(draws, MASK, min_mean_run=MIN_RUN, max_reference_candidates=7)
    flat = draws.reshape(C * 6, N, T)
    cand = np.unique(np.linspace(0, C * 6 - 1, 7).round().astype(int))
    dist = np.array([[normalised_hamming(flat[i], flat[j]) for j in cand] for i in cand])
    best = cand[np.argmin(dist.sum(axis=1))]
    ref = res.summary["reference"]
    assert ref["draw"] == [int(best // 6), int(best % 6)] and ref["draw"][0] != 0
    assert ref["mean_distance"] == pytest.approx(dist.sum(axis=1).min() / (cand.size - 1))
    assert ref["num_candidates"] == cand.size


def test_masked_frames_never_count():
    rng = np.random.default_rng(7)
    draws = _flip(rng, _draws(_segmentation(rng)))
    mask = np.ones((N, T), bool)
    mask[0, 30:50] = False
    mask[1, 100:] = False
    garbage = draws.copy()
    garbage[:, :, ~mask] = rng.integers(0, 40, size=garbage[:, :, ~mask].shape)
    a = persistent_diagnostics(draws, mask, min_mean_run=MIN_RUN)
    b = persistent_diagnostics(garbage, mask, min_mean_run=MIN_RUN)
    assert a.summary == b.summary
    frames = b.co_assignment["frames"].reshape(-1, 2)
    assert mask[frames[:, 0], frames[:, 1]].all()


def test_json_ready_seeded_and_wrappable():
    rng = np.random.default_rng(8)
    draws = _flip(rng, _draws(_segmentation(rng), num_draws=20))
    one = persistent_diagnostics(draws, MASK, min_mean_run=MIN_RUN, num_pairs=300, seed=3)
    two = persistent_diagnostics(draws, MASK, min_mean_run=MIN_RUN, num_pairs=300, seed=3)
    other = persistent_diagnostics(draws, MASK, min_mean_run=MIN_RUN, num_pairs=300, seed=4)
    assert json.loads(json.dumps(one.summary)) == one.summary
    assert json.dumps(one.summary) == json.dumps(two.summary)
    np.testing.assert_array_equal(one.co_assignment["frames"], two.co_assignment["frames"])
    assert not np.array_equal(one.co_assignment["frames"], other.co_assignment["frames"])
    assert one.summary["num_pairs"] == 300
    assert set(one.summary["jaccard"]) == {"0", "1", "2", "3"}
    idata = one.to_inference_data()
    assert idata.posterior["H_P"].shape == (C, 20)
    assert idata.posterior["jaccard"].shape == (C, 20, 4)
    assert idata.posterior["persistent_state"].values.tolist() == [0, 1, 2, 3]


def test_chain_ess_of_autocorrelated_series():
    rng = np.random.default_rng(9)
    phi, length = 0.8, 4000
    x = np.zeros((20, length))
    eps = rng.normal(size=x.shape)
    for t in range(1, length):
        x[:, t] = phi * x[:, t - 1] + eps[:, t]
    expected = length * (1 - phi) / (1 + phi)
    assert np.mean(_chain_ess(x)) == pytest.approx(expected, rel=0.15)
    assert np.mean(_chain_ess(rng.normal(size=(20, 500)))) == pytest.approx(500, rel=0.1)
    np.testing.assert_array_equal(_chain_ess(np.ones((2, 50))), 50.0)


@pytest.mark.parametrize("states, mask, kwargs, error, match", [
    (np.zeros((4, 10, 2)), np.ones((10, 2), bool), {}, ValueError, "states"),
    (np.zeros((1, 10, 2, 5), int), np.ones((2, 5), bool), {}, ValueError, "states"),
    (np.zeros((2, 10, 2, 5), int), np.ones((2, 6), bool), {}, ValueError, "mask"),
    (np.zeros((2, 10, 2, 5), int), np.ones((2, 5), int), {}, TypeError, "mask"),
    (np.zeros((2, 10, 2, 5), int), np.ones((2, 5), bool), {"min_share": 0.0}, ValueError,
     "min_share"),
    (np.zeros((2, 10, 2, 5), int), np.ones((2, 5), bool), {"min_share": 1.5}, ValueError,
     "min_share"),
    (np.zeros((2, 10, 2, 5), int), np.ones((2, 5), bool), {"min_mean_run": -1}, ValueError,
     "min_mean_run"),
    (np.zeros((2, 10, 2, 5)), np.ones((2, 5), bool), {}, TypeError, "states"),
    (-np.ones((2, 10, 2, 5), int), np.ones((2, 5), bool), {}, ValueError, "states"),
    (np.zeros((2, 10, 2, 5), int), np.ones((2, 5), bool), {"num_pairs": 0}, ValueError,
     "num_pairs"),
])
def test_bad_input_names_the_argument(states, mask, kwargs, error, match):
    kwargs = {"min_mean_run": 2, **kwargs}
    with pytest.raises(error, match=match):
        persistent_diagnostics(states, mask, **kwargs)


def test_persistent_states_bad_input():
    with pytest.raises(ValueError, match="z"):
        persistent_states(np.zeros(5, int), np.ones(5, bool), min_mean_run=1)
    with pytest.raises(ValueError, match="mask"):
        persistent_states(np.zeros((2, 5), int), np.ones((2, 4), bool), min_mean_run=1)
    with pytest.raises(ValueError, match="min_share"):
        persistent_states(np.zeros((2, 5), int), np.ones((2, 5), bool), min_mean_run=1,
                          min_share=2.0)
