"""Per-row contamination and the pooled human factor (inference/certificate.py): the
stratified confusion bounds against scipy, the per-row slack covering what decode errors do to
each row of a simulated log (errors depend on the true label, as (A2) allows), the lane-pooled
factored set covering the testbed's T, and a negative control where pooling is false."""

import math

import numpy as np
import pytest
from scipy import stats

from inference.certificate import (
    ConfusionBounds,
    confusion_bounds,
    log_transition_confidence_set,
    row_contamination_bounds,
    split_budget,
)


def _decode(rng, truth, confusion):
    """Each epoch's decode drawn from its true label's confusion row, independently."""
    cdf = np.cumsum(confusion[truth], axis=-1)
    return np.minimum((rng.random(truth.shape)[..., None] > cdf).sum(-1), len(confusion) - 1)


def _confusion(K, rng, worst=0.02):
    C = rng.uniform(0, worst / (K - 1), size=(K, K))
    np.fill_diagonal(C, 0.0)
    np.fill_diagonal(C, 1.0 - C.sum(1))
    return C


def test_confusion_bounds_are_one_sided_clopper_pearson_per_stratum_and_the_largest():
    true = np.array([0, 0, 0, 1, 1, 0, 1, 1, 1, 0])
    dec = np.array([0, 1, 0, 1, 0, 0, 1, 1, 1, 1])
    stratum = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    b = confusion_bounds(true, dec, 2, 0.1, stratum=stratum, num_strata=2)
    # stratum 0: label 0 has 1 error in 3, label 1 has 1 in 2; stratum 1: 1 in 2, 0 in 3.
    tail = 0.05 / 4
    want = [[stats.beta.ppf(1 - tail, 2, 2), stats.beta.ppf(1 - tail, 2, 1)],
            [stats.beta.ppf(1 - tail, 2, 1), stats.beta.ppf(1 - tail, 1, 3)]]
    assert np.allclose(b.stratum_error_upper, want)
    assert np.allclose(b.error_upper, np.max(want, axis=0))
    pair_tail = 0.05 / 4
    assert b.pair_upper[0, 1] == pytest.approx(max(stats.beta.ppf(1 - pair_tail, 2, 2),
                                                   stats.beta.ppf(1 - pair_tail, 2, 1)))
    assert np.all(np.diag(b.pair_upper) == 0)
    assert b.trials.tolist() == [[3, 2], [2, 3]]
    with pytest.raises(ValueError, match=r"stratum\[1\] = 5"):
        confusion_bounds(true, dec, 2, 0.1, stratum=np.r_[0, 5, stratum[2:]], num_strata=2)
    with pytest.raises(ValueError, match="decoded"):
        confusion_bounds(true, dec[:-1], 2, 0.1)


def _chain(rng, T, steps):
    num_actions, S, _ = T.shape
    cdf = np.cumsum(T, axis=-1)
    s = np.zeros(steps, np.int64)
    a = rng.integers(num_actions, size=steps)
    s[0] = rng.integers(S)
    u = rng.random(steps)
    for t in range(1, steps):
        s[t] = min(int((u[t] > cdf[a[t - 1], s[t - 1]]).sum()), S - 1)
    return s, a


def test_row_slack_covers_every_rows_true_change():
    """All rows at once: |n - n_hat| <= visit and |k - k_hat| <= count in >= 1 - delta of the
    repetitions; the true counts are known here, so each inequality is checked exactly."""
    rng = np.random.default_rng(11)
    K, X, A = 3, 2, 2
    S = K * X
    T = rng.dirichlet(np.full(S, 0.7), size=(A, S))
    C = _confusion(K, rng, worst=0.06)
    delta = 0.05
    calib = np.repeat(np.arange(K), 3000)
    reps, steps, misses = 40, 6000, 0
    for _ in range(reps):
        bounds = confusion_bounds(calib, _decode(rng, calib, C), K, 0.01)
        s, a = _chain(rng, T, steps)
        d, x = s // X, s % X
        d_hat = _decode(rng, d, C)
        group = x[:-1] * A + a[:-1]
        slack = row_contamination_bounds(d_hat[:-1], d_hat[1:], group, X * A, bounds, delta)
        n = np.zeros((X * A, K), int)
        n_hat = np.zeros((X * A, K), int)
        np.add.at(n, (group, d[:-1]), 1)
        np.add.at(n_hat, (group, d_hat[:-1]), 1)
        k = np.zeros((X * A, K, K), int)
        k_hat = np.zeros((X * A, K, K), int)
        np.add.at(k, (group, d[:-1], d[1:]), 1)
        np.add.at(k_hat, (group, d_hat[:-1], d_hat[1:]), 1)
        ok = (np.all(np.abs(n - n_hat) <= slack.visit)
              and np.all(np.abs(k - k_hat) <= slack.count[..., None]))
        misses += not ok
        # Row slack is the row's own: rows far from the group total.
        assert np.any(slack.visit < slack.group_errors[:, None])
    level = delta + 0.01
    assert misses / reps <= level + 3 * math.sqrt(level * (1 - level) / reps)


def test_row_slack_names_bad_input():
    b = ConfusionBounds(np.full(2, 0.1), np.full((2, 2), 0.1), np.full((1, 2), 0.1),
                        np.ones((1, 2)), np.ones((1, 2, 2)), 0.1)
    with pytest.raises(ValueError, match="same length"):
        row_contamination_bounds([0, 1], [0], [0, 0], 1, b, 0.1)
    with pytest.raises(ValueError, match=r"group\[0\] = 3"):
        row_contamination_bounds([0], [1], [3], 2, b, 0.1)


def _testbed_log(seed, epochs, config, T=None):
    import jax

    from models import driving

    if T is None:
        log = driving.interaction_log(jax.random.PRNGKey(seed), config, epochs,
                                      with_frames=False)
        return log.states, log.actions
    return _chain(np.random.default_rng(seed), T, epochs + 1)


def _pooled_sets(states, actions, config, rng, C, budget, K_known, pool):
    nb, X, A = C.shape[0], config.num_lanes * 2, 3
    calib = np.repeat(np.arange(nb), 2000)
    bounds = confusion_bounds(calib, _decode(rng, calib, C), nb, budget["decoder"])
    decoded = _decode(rng, states // X, C) * X + states % X
    common = dict(delta_transitions=budget["transitions"],
                  delta_contamination=budget["contamination"], known=K_known)
    mask = np.ones((1, states.size), bool)
    _, pooled, _ = log_transition_confidence_set(decoded[None], actions[None], mask, nb, X, A,
                                                 bounds, pool=pool, **common)
    _, per_lane, _ = log_transition_confidence_set(decoded[None], actions[None], mask, nb, X,
                                                   A, bounds, **common)
    return pooled, per_lane


def test_lane_pooled_set_covers_the_testbed_and_is_narrower():
    from models import driving

    config = driving.TestbedConfig()
    dm = driving.decision_model(config)
    K_known = driving.environment_factor(config)
    pool = np.arange(config.num_lanes * 2) % 2  # x = lane * 2 + front: class = front
    budget = split_budget(0.1)
    rng = np.random.default_rng(2)
    C = _confusion(6, rng, worst=0.01)
    reps, misses, narrower = 8, 0, 0
    for r in range(reps):
        states, actions = _testbed_log(r, 20_000, config)
        pooled, per_lane = _pooled_sets(states, actions, config, rng, C, budget, K_known, pool)
        misses += not np.all((pooled.lower <= dm.T + 1e-12) & (dm.T <= pooled.upper + 1e-12))
        support = dm.T > 0
        narrower += np.mean((pooled.upper - pooled.lower)[support]) < np.mean(
            (per_lane.upper - per_lane.lower)[support])
    level = budget["transitions"] + budget["contamination"] + budget["decoder"]
    assert misses / reps <= level + 3 * math.sqrt(level * (1 - level) / reps)
    assert narrower == reps


def test_pooling_a_human_factor_that_depends_on_the_lane_is_caught():
    """Negative control: the driver drifts right from the left lanes only, so pooling the
    human factor over lanes is false; with enough data the pooled set misses T, and the
    per-lane set does not."""
    from models import driving

    config = driving.TestbedConfig()
    dm = driving.decision_model(config)
    K_known = driving.environment_factor(config)
    nb, nl = 6, config.num_lanes
    X = nl * 2
    A, S, _ = dm.T.shape
    H = dm.T.reshape(A, S, nb, X).sum(-1)
    d, lane = np.arange(S) // X, (np.arange(S) % X) // 2
    left = lane < nl // 2
    # In the left lanes, straight driving is twice as likely to turn right next.
    straight, right = driving.BEHAVIOURS.index("straight"), driving.BEHAVIOURS.index(
        "turn_right")
    rows = left & (d == straight)
    H[:, rows, right] *= 2.0
    H /= H.sum(-1, keepdims=True)
    T = (H[..., None] * K_known[None]).reshape(A, S, S)
    budget = split_budget(0.1)
    rng = np.random.default_rng(4)
    C = _confusion(nb, rng, worst=0.005)
    pool = np.arange(X) % 2
    states, actions = _testbed_log(0, 200_000, config, T=T)
    pooled, per_lane = _pooled_sets(states, actions, config, rng, C, budget, K_known, pool)
    assert not np.all((pooled.lower <= T + 1e-12) & (T <= pooled.upper + 1e-12))
    assert np.all((per_lane.lower <= T + 1e-12) & (T <= per_lane.upper + 1e-12))


def test_pool_needs_the_known_factor_and_valid_classes():
    from models import driving

    config = driving.TestbedConfig()
    X = config.num_lanes * 2
    b = confusion_bounds(np.arange(6), np.arange(6), 6, 0.1)
    states = np.arange(12)[None] % (6 * X)
    actions = np.zeros((1, 12), int)
    mask = np.ones((1, 12), bool)
    common = dict(delta_transitions=0.05, delta_contamination=0.05)
    with pytest.raises(ValueError, match="known"):
        log_transition_confidence_set(states, actions, mask, 6, X, 3, b, pool=np.zeros(X, int),
                                      **common)
    with pytest.raises(ValueError, match="pool"):
        log_transition_confidence_set(states, actions, mask, 6, X, 3, 0.1,
                                      pool=np.zeros(X, int), **common)
    with pytest.raises(ValueError, match="every class"):
        log_transition_confidence_set(states, actions, mask, 6, X, 3, b,
                                      pool=np.full(X, 1), known=driving.environment_factor(config),
                                      **common)
