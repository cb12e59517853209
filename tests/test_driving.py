"""Tests of the driver-assistance testbed (models/driving.py)."""

import math

import jax
import numpy as np
import pytest
from scipy import stats

import models.driving as dr

CFG = dr.TestbedConfig()
ALPHA = 1e-3  # false-alarm rate of each statistical test below


@pytest.fixture(scope="module")
def demo():
    return dr.demonstrations(jax.random.PRNGKey(7), CFG, num_sequences=4, num_frames=14000)


@pytest.fixture(scope="module")
def class_gaussians():
    """Per-behaviour mean / covariance of 20000 steady-state frames (float64 statistics)."""
    means, covs = [], []
    for b in range(len(dr.BEHAVIOURS)):
        x = dr.sample_frames(jax.random.PRNGKey(100 + b), b, 20000, CFG).astype(np.float64)
        means.append(x.mean(axis=0))
        covs.append(np.cov(x.T))
    return np.array(means), np.array(covs)


# --------------------------------------------------------------------------- config & indices


@pytest.mark.parametrize("change, field", [
    ({"num_lanes": 0}, "num_lanes"),
    ({"noise_std": -1.0}, "noise_std"),
    ({"mean_dwell_s": (3.0, 2.5)}, "mean_dwell_s"),
    ({"mean_dwell_s": (0.4, 2.5, 2.5, 4.0, 3.0, 2.5)}, "mean_dwell_s"),
    ({"travel_s": 1.0}, "travel_s"),
    ({"front_appear": 1.5}, "front_appear"),
    ({"action_exit_boost": (0.0, 0.3, 1.2)}, "action_exit_boost"),
    ({"reward_table": ((0.0, 1.0),)}, "reward_table"),
    ({"start_lane": 5}, "start_lane"),
])
def test_config_rejects_bad_values(change, field):
    with pytest.raises(ValueError, match=f"TestbedConfig.{field}"):
        dr.TestbedConfig(**change)


def test_state_index_roundtrip():
    s = np.arange(CFG.num_states)
    d, lane, f = dr.split_state(s, CFG)
    assert CFG.num_states == 60
    assert np.array_equal(dr.state_index(d, lane, f, CFG), s)
    assert dr.state_index(1, 3, 1, CFG) == (1 * 5 + 3) * 2 + 1
    names = dr.state_names(CFG)
    assert names[dr.state_index(dr.PHONE, 2, 1, CFG)] == "phone|lane2|front"


# --------------------------------------------------------------------------- decision truth


def test_decision_model_is_stochastic_and_in_range():
    m = dr.decision_model(CFG)
    assert m.T.shape == (3, 60, 60) and m.R.shape == (60, 3) and m.b0.shape == (60,)
    assert m.T.dtype == np.float64
    assert (m.T >= 0).all()
    np.testing.assert_allclose(m.T.sum(axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(m.b0.sum(), 1.0, atol=1e-12)
    assert np.abs(m.R).max() <= 1.0
    assert m.action_names == dr.ACTIONS and len(m.state_names) == 60
    # The paper's example: warning with the driver on the phone and a car in front is rewarded,
    # and is the best action there; a needless warning costs.
    s_danger = dr.state_index(dr.PHONE, 2, 1, CFG)
    assert m.R[s_danger, dr.WARNING] > 0 and m.R[s_danger].argmax() == dr.WARNING
    assert m.R[dr.state_index(dr.STRAIGHT, 2, 1, CFG), dr.WARNING] < 0
    # b0: straight, middle lane, front at its stationary probability.
    p = CFG.front_appear / (CFG.front_appear + CFG.front_leave)
    assert m.b0[dr.state_index(dr.STRAIGHT, 2, 1, CFG)] == pytest.approx(p)


def test_lane_bounds_and_shifts_in_T():
    m = dr.decision_model(CFG)
    delta = dr.lane_shift(CFG)
    _, s_idx, s2_idx = np.nonzero(m.T > 0)
    d, lane, _ = dr.split_state(s_idx, CFG)
    d2, lane2, _ = dr.split_state(s2_idx, CFG)
    assert ((lane2 >= 0) & (lane2 < CFG.num_lanes)).all()
    np.testing.assert_array_equal(lane2, np.clip(lane + delta[d, d2], 0, CFG.num_lanes - 1))
    # At the left edge an entered left turn keeps the lane.
    s = dr.state_index(dr.STRAIGHT, 0, 0, CFG)
    assert m.T[0, s, dr.state_index(dr.TURN_LEFT, 0, 0, CFG)] > 0


def test_actions_shorten_distractions():
    P = dr.behaviour_transitions(CFG)
    for d in dr.DISTRACTIONS:
        leave = P[:, 0, d, dr.STRAIGHT]
        assert leave[dr.NONE] < leave[dr.ADVICE] < leave[dr.WARNING]
    onset = P[:, 0, dr.STRAIGHT, dr.PHONE]
    assert onset[dr.NONE] > onset[dr.ADVICE] > onset[dr.WARNING]
    # Mean dwell under "none" is the configured one (geometric in epochs).
    dwell_epochs = 1.0 / (1.0 - np.diag(P[dr.NONE, 0]))
    np.testing.assert_allclose(dwell_epochs * CFG.epoch_s, CFG.mean_dwell_s)


def _pooled_chi_square_p(seed, num_epochs=40000):
    """Pooled Pearson chi-square p-value of simulated transition counts against T.

    Per visited (s, a) row, next-state cells with expected count < 5 are merged into one bin;
    transitions with T = 0 must never occur.
    """
    m = dr.decision_model(CFG)
    log = dr.interaction_log(jax.random.PRNGKey(seed), CFG, num_epochs=num_epochs,
                             with_frames=False)
    counts = np.zeros_like(m.T)
    np.add.at(counts, (log.actions, log.states[:-1], log.states[1:]), 1)
    assert counts[m.T == 0].sum() == 0
    stat, dof = 0.0, 0
    for a, s in zip(*np.nonzero(counts.sum(axis=-1))):
        n = counts[a, s].sum()
        expected = n * m.T[a, s]
        big = expected >= 5
        obs = np.r_[counts[a, s][big], counts[a, s][~big].sum()]
        exp = np.r_[expected[big], expected[~big].sum()]
        keep = exp > 0
        if keep.sum() < 2:
            continue
        stat += (((obs - exp) ** 2)[keep] / exp[keep]).sum()
        dof += keep.sum() - 1
    assert dof > 100  # the log explores many rows
    return stats.chi2.sf(stat, dof)


def test_interaction_log_follows_T_chi_square():
    """interaction_log follows T: pooled chi-square at false-alarm rate ALPHA."""
    assert _pooled_chi_square_p(3) > ALPHA


@pytest.mark.slow
def test_chi_square_p_values_are_uniform():
    """Calibration of the test above: over 40 seeds its p-values are Uniform(0, 1) (KS test,
    false alarm ALPHA), so the default-tier check has its stated false-alarm rate."""
    p = [_pooled_chi_square_p(1000 + i, num_epochs=20000) for i in range(40)]
    assert stats.kstest(p, "uniform").pvalue > ALPHA


def test_interaction_log_follows_factors_chi_square():
    """The factors one by one (more power per factor than the pooled test): behaviour counts
    per (a, f, d) against P_a(d'|d, f), front-vehicle counts against its 2-state chain; each at
    false-alarm rate ALPHA."""
    log = dr.interaction_log(jax.random.PRNGKey(4), CFG, num_epochs=40000, with_frames=False)
    P = dr.behaviour_transitions(CFG)
    cb = np.zeros_like(P)
    np.add.at(cb, (log.actions, log.front[:-1], log.behaviour[:-1], log.behaviour[1:]), 1)
    cf = np.zeros((2, 2))
    np.add.at(cf, (log.front[:-1], log.front[1:]), 1)
    for counts, probs in ((cb.reshape(-1, 6), P.reshape(-1, 6)),
                          (cf, dr.front_transitions(CFG))):
        assert counts[probs == 0].sum() == 0
        stat, dof = 0.0, 0
        for obs, p in zip(counts, probs):
            keep = p > 0
            if obs.sum() == 0 or keep.sum() < 2:
                continue
            expected = obs.sum() * p[keep]
            assert expected.min() >= 5  # the chi-square approximation holds
            stat += ((obs[keep] - expected) ** 2 / expected).sum()
            dof += keep.sum() - 1
        assert stats.chi2.sf(stat, dof) > ALPHA, (stat, dof)


def test_interaction_log_layout_and_policy():
    log = dr.interaction_log(jax.random.PRNGKey(0), CFG, num_epochs=50, policy=[0.0, 0.0, 1.0])
    assert log.states.shape == (51,) and log.actions.shape == (50,)
    assert (log.actions == dr.WARNING).all()
    assert log.frames.shape == (51, CFG.epoch_frames, 9) and log.mask.shape == (51, 60)
    d, lane, f = dr.split_state(log.states, CFG)
    np.testing.assert_array_equal(d, log.behaviour)
    np.testing.assert_array_equal(lane, log.lane)
    np.testing.assert_array_equal(f, log.front)
    np.testing.assert_array_equal(log.mask, ~np.isnan(log.frames).any(axis=-1))
    with pytest.raises(ValueError, match="policy rows must sum to 1"):
        dr.interaction_log(0, CFG, num_epochs=5, policy=[0.5, 0.5, 0.5])
    with pytest.raises(ValueError, match="policy must have shape"):
        dr.interaction_log(0, CFG, num_epochs=5, policy=np.ones((3, 3)) / 3)


# --------------------------------------------------------------------------- frames


def test_determinism_per_seed():
    a = dr.demonstrations(jax.random.PRNGKey(11), CFG, num_sequences=2, num_frames=600)
    b = dr.demonstrations(jax.random.PRNGKey(11), CFG, num_sequences=2, num_frames=600)
    c = dr.demonstrations(jax.random.PRNGKey(12), CFG, num_sequences=2, num_frames=600)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.y, c.y, equal_nan=True)
    s1 = dr.sample_frames(5, "phone", 10, CFG)
    np.testing.assert_array_equal(s1, dr.sample_frames(jax.random.PRNGKey(5), 3, 10, CFG))


def test_demonstrations_layout(demo):
    N, T = 4, 14000
    assert demo.y.shape == (N, T, 9) and demo.mask.shape == (N, T)
    assert demo.mask.dtype == bool and demo.y.dtype == np.float32
    K = math.ceil(T / CFG.epoch_frames)
    assert demo.epoch_states.shape == (N, K) and demo.epoch_actions.shape == (N, K)
    assert (demo.action == dr.NONE).all()
    # Labels are constant inside an epoch and agree with the epoch-level states.
    epoch = np.arange(T) // CFG.epoch_frames
    d, lane, f = dr.split_state(demo.epoch_states, CFG)
    np.testing.assert_array_equal(demo.behaviour, d[:, epoch])
    np.testing.assert_array_equal(demo.lane, lane[:, epoch])
    np.testing.assert_array_equal(demo.front, f[:, epoch])
    # All six behaviours occur, with dwell times of seconds.
    assert set(np.unique(demo.behaviour)) == set(range(6))
    segments = (np.diff(demo.behaviour, axis=1) != 0).sum() + N
    mean_dwell_s = N * T / segments / CFG.frame_rate
    assert 1.5 < mean_dwell_s < 6.0


def test_lanes_stay_in_bounds_and_change_on_turn_entry(demo):
    assert ((demo.lane >= 0) & (demo.lane < CFG.num_lanes)).all()
    d, lane, _ = dr.split_state(demo.epoch_states, CFG)
    delta = dr.lane_shift(CFG)[d[:, :-1], d[:, 1:]]
    np.testing.assert_array_equal(lane[:, 1:],
                                  np.clip(lane[:, :-1] + delta, 0, CFG.num_lanes - 1))
    assert (np.abs(np.diff(lane, axis=1)) > 0).any()


def test_dropouts_masked_exactly_where_nan(demo):
    nan = np.isnan(demo.y).reshape(4, 14000, 3, 3)
    # A marker is missing in all three coordinates or none.
    assert (nan.all(axis=-1) == nan.any(axis=-1)).all()
    np.testing.assert_array_equal(nan.any(axis=-1), demo.missing)
    np.testing.assert_array_equal(demo.mask, ~nan.any(axis=(-1, -2)))
    assert np.isfinite(demo.y[demo.mask]).all()
    # Dropouts come in runs of mean length about dropout_mean_length, at about the set rate.
    rate = demo.missing.mean()
    assert 0.3 * CFG.dropout_rate < rate < 3 * CFG.dropout_rate
    starts = (demo.missing[:, 1:] & ~demo.missing[:, :-1]).sum()
    assert 3.0 < demo.missing.sum() / max(starts, 1) < 4 * CFG.dropout_mean_length


def _analytic_moments(behaviour, config):
    """Exact mean and variance per coordinate of the steady-state frame law.

    theta ~ N(theta0, s^2): E sin = sin(theta0) e^{-s^2/2}, E cos = cos(theta0) e^{-s^2/2},
    Var sin = (1 - e^{-2 s^2} cos 2 theta0) / 2 - (E sin)^2, Var cos likewise with +.
    """
    P, W = dr._pose_tables(config)
    th0, s = P[behaviour, 0], W[behaviour, 0]
    hub = np.asarray(config.hub)

    def rim_moments(offset, radius):
        a = th0 + offset
        es, ec = np.sin(a) * np.exp(-s**2 / 2), np.cos(a) * np.exp(-s**2 / 2)
        vs = (1 - np.exp(-2 * s**2) * np.cos(2 * a)) / 2 - es**2
        vc = (1 + np.exp(-2 * s**2) * np.cos(2 * a)) / 2 - ec**2
        return hub + radius * np.array([0, es, ec]), radius**2 * np.array([0, vs, vc])

    m_l, v_l = rim_moments(np.pi / 2, config.rim_radius)
    m_r, v_r = rim_moments(-np.pi / 2, config.rim_radius)
    m_w, v_w = rim_moments(0.0, config.wheel_marker_radius)
    mean = np.r_[m_l + P[behaviour, 1:4], m_r + P[behaviour, 4:7], m_w]
    var = np.r_[v_l + W[behaviour, 1:4] ** 2, v_r + W[behaviour, 4:7] ** 2, v_w]
    return mean, var + config.noise_std**2


@pytest.mark.parametrize("behaviour", range(6))
def test_sample_frames_moments(behaviour, x64):
    n = 40000
    x = dr.sample_frames(jax.random.PRNGKey(behaviour), behaviour, n, CFG)
    assert x.shape == (n, 9) and x.dtype == np.float64
    mean, var = _analytic_moments(behaviour, CFG)
    # Nine means and nine variances, Bonferroni over the 18 at ALPHA; near-Gaussian frames.
    z_crit = stats.norm.isf(ALPHA / 36)
    se_mean = np.sqrt(var / n)
    assert (np.abs(x.mean(axis=0) - mean) < z_crit * se_mean).all()
    se_var = var * np.sqrt(2.0 / (n - 1))
    assert (np.abs(x.var(axis=0, ddof=1) - var) < z_crit * se_var).all()


def test_behaviours_distinguishable_nearest_mean(class_gaussians):
    """Design goal: a nearest-class-mean classifier on fresh steady-state frames beats 95%."""
    means, _ = class_gaussians
    correct = 0
    for b in range(6):
        x = dr.sample_frames(jax.random.PRNGKey(200 + b), b, 5000, CFG)
        pred = ((x[:, None, :] - means[None]) ** 2).sum(-1).argmin(-1)
        correct += (pred == b).sum()
    assert correct / (6 * 5000) > 0.95


def test_demonstration_frames_decode_to_true_behaviour(demo, class_gaussians):
    """Frame-wise Gaussian ML decoding of the demonstrations (no temporal smoothing) already
    meets the downstream target Hamming <= 0.05: travel frames are few and poses distinct."""
    means, covs = class_gaussians
    y = demo.y[demo.mask].astype(np.float64)
    truth = demo.behaviour[demo.mask]
    ll = np.stack([stats.multivariate_normal(means[k], covs[k]).logpdf(y) for k in range(6)], -1)
    assert (ll.argmax(-1) != truth).mean() <= 0.05


def test_float64_under_x64(x64):
    d = dr.demonstrations(jax.random.PRNGKey(0), CFG, num_sequences=1, num_frames=300)
    assert d.y.dtype == np.float64


def test_steady_pose_geometry():
    pose = dr.steady_pose(CFG).reshape(6, 3, 3)
    # Hands on the wheel sit on the rim; the wheel marker on its spoke radius.
    hub = np.asarray(CFG.hub)
    for b in (dr.STRAIGHT, dr.TURN_LEFT, dr.TURN_RIGHT):
        np.testing.assert_allclose(np.linalg.norm(pose[b, :2] - hub, axis=-1), CFG.rim_radius,
                                   rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(pose[:, 2] - hub, axis=-1),
                               CFG.wheel_marker_radius, rtol=1e-5)
    # Turning left moves the wheel marker to the left (+y); the right hand goes to its targets.
    assert pose[dr.TURN_LEFT, 2, 1] > 0 > pose[dr.TURN_RIGHT, 2, 1]
    np.testing.assert_allclose(pose[dr.PHONE, 1], CFG.phone_target, atol=1e-6)
    np.testing.assert_allclose(pose[dr.CONSOLE, 1], CFG.console_target, atol=1e-6)
    np.testing.assert_allclose(pose[dr.MIRROR, 1], CFG.mirror_target, atol=1e-6)


def test_fig_trajectories_tiny(tmp_path):
    import json

    from experiments import fig_trajectories

    out = fig_trajectories.run(scale="tiny", seed=0, out_dir=tmp_path)
    for name in fig_trajectories.OUTPUTS:
        assert (tmp_path / f"{name}.png").stat().st_size > 0
        assert json.loads((tmp_path / f"{name}.json").read_text())
    traj = out["trajectories"]
    start, stop = traj["frame_range"]
    assert sum(traj["window_behaviour_frames"].values()) == stop - start
    assert out["testbed"]["num_states"] == 60 and out["testbed"]["r_max"] <= 1.0
