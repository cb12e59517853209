"""Tests of the driver-assistance testbed (models/driving.py)."""

import dataclasses
import math

import jax
import numpy as np
import pytest
from scipy import stats

import models.driving as dr
from inference.observation import MISSING, ml_decode

CFG = dr.TestbedConfig()  # the realistic default profile
CLEAN = dr.TestbedConfig.profile("clean")  # the earlier, perfectly separable testbed
ALPHA = 1e-3  # false-alarm rate of each statistical test below


@pytest.fixture(scope="module")
def demo():
    return dr.demonstrations(jax.random.PRNGKey(7), CFG, num_sequences=4, num_frames=14000)


@pytest.fixture(scope="module")
def clean_demo():
    return dr.demonstrations(jax.random.PRNGKey(7), CLEAN, num_sequences=4, num_frames=14000)


def _class_gaussians(config, num_frames=20000, seed=100):
    """Per-behaviour mean / covariance of steady-state frames (float64 statistics)."""
    means, covs = [], []
    for b in range(len(dr.BEHAVIOURS)):
        x = dr.sample_frames(jax.random.PRNGKey(seed + b), b, num_frames, config)
        x = x.astype(np.float64)
        means.append(x.mean(axis=0))
        covs.append(np.cov(x.T))
    return np.array(means), np.array(covs)


@pytest.fixture(scope="module")
def clean_gaussians():
    return _class_gaussians(CLEAN)


@pytest.fixture(scope="module")
def default_gaussians():
    return _class_gaussians(CFG)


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


@pytest.mark.parametrize("change, error, match", [
    ({"driver_offset_std": (0.0,) * 6}, ValueError, r"driver_offset_std: must have 7"),
    ({"driver_offset_std": (0.0, 0.0, -0.01, 0.0, 0.0, 0.0, 0.0)}, ValueError,
     r"driver_offset_std: entry \[2\]"),
    ({"driver_offset_std": (0.0,) * 6 + (float("nan"),)}, ValueError,
     r"driver_offset_std: entry \[6\] = nan must be finite"),
    ({"driver_offset_std": 0.02}, TypeError, "driver_offset_std must be a sequence"),
    ({"driver_offset_std": (0.0,) * 6 + ("a",)}, TypeError, r"driver_offset_std\[6\] must be"),
    ({"turn_offset_std": -0.1}, ValueError, "turn_offset_std: must be >= 0"),
    ({"turn_offset_std": float("inf")}, ValueError, "turn_offset_std: must be finite"),
    ({"turn_offset_std": "0.1"}, TypeError, "turn_offset_std must be a number"),
    ({"target_offset_std": -1.0}, ValueError, "target_offset_std: must be >= 0"),
    ({"target_offset_std": True}, TypeError, "target_offset_std must be a number"),
    ({"one_hand_prob": 1.5}, ValueError, "one_hand_prob: must be a probability"),
    ({"one_hand_prob": None}, TypeError, "one_hand_prob must be a number"),
    ({"rest_target": (0.2, -0.25)}, ValueError, "rest_target: must have 3"),
    ({"rest_target": (0.2, float("nan"), 0.5)}, ValueError, r"rest_target: entry \[1\]"),
    ({"turn_wobble_std": -0.1}, ValueError, "turn_wobble_std: must be >= 0"),
    ({"travel_s": 0.5}, ValueError, "travel_s: travel must end inside one epoch"),
])
def test_config_rejects_bad_driver_fields(change, error, match):
    """The new fields follow CONTRIBUTING.md: TypeError for a wrong type, ValueError naming
    the field (and the entry) for a wrong value."""
    with pytest.raises(error, match=match):
        dr.TestbedConfig(**change)


def test_profiles():
    assert set(dr.PROFILES) == {"default", "clean"}
    assert dr.TestbedConfig.profile() == dr.TestbedConfig.profile("default") == CFG
    assert dr.DEFAULT_CONFIG == CFG
    # The default is the realistic testbed: slow wobble, travel of a reach, driver offsets.
    assert CFG.wobble_tau_s >= 0.5 and CFG.travel_s >= 0.1
    assert CFG.travel_frames < CFG.epoch_frames  # travel ends inside one epoch
    assert min(CFG.driver_offset_std[1:]) > 0 and CFG.turn_offset_std > 0
    assert CFG.target_offset_std > 0 and 0 < CFG.one_hand_prob < 1
    # The clean profile is the earlier testbed, field by field.
    earlier = {"noise_std": 0.003, "dropout_rate": 0.005, "dropout_mean_length": 12.0,
               "travel_s": 0.05, "steer_angle": 0.6, "wobble_tau_s": 0.1,
               "steer_wobble_std": 0.02, "turn_wobble_std": 0.02, "hand_wobble_std": 0.004,
               "away_wobble_std": 0.012, "driver_offset_std": (0.0,) * 7,
               "turn_offset_std": 0.0, "target_offset_std": 0.0, "one_hand_prob": 0.0}
    assert {name: getattr(CLEAN, name) for name in earlier} == earlier
    # Everything else is shared, and further changes go through the same validation.
    shared = {f.name for f in dataclasses.fields(dr.TestbedConfig)} - set(earlier)
    assert all(getattr(CLEAN, name) == getattr(CFG, name) for name in shared)
    assert dr.TestbedConfig.profile("clean", noise_std=0.01).noise_std == 0.01
    assert dr.TestbedConfig.profile("clean", noise_std=0.01).travel_s == 0.05
    with pytest.raises(ValueError, match="profile name must be one of"):
        dr.TestbedConfig.profile("noisy")
    with pytest.raises(TypeError, match="profile name must be a str"):
        dr.TestbedConfig.profile(0)
    with pytest.raises(ValueError, match="TestbedConfig.noise_std"):
        dr.TestbedConfig.profile("clean", noise_std=-1.0)
    with pytest.raises(TypeError):
        dr.PROFILES["clean"]["noise_std"] = 0.0  # read-only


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


@pytest.mark.parametrize("config", [CFG, CLEAN], ids=["default", "clean"])
def test_determinism_per_seed(config):
    a = dr.demonstrations(jax.random.PRNGKey(11), config, num_sequences=2, num_frames=600)
    b = dr.demonstrations(jax.random.PRNGKey(11), config, num_sequences=2, num_frames=600)
    c = dr.demonstrations(jax.random.PRNGKey(12), config, num_sequences=2, num_frames=600)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.y, c.y, equal_nan=True)
    s1 = dr.sample_frames(5, "phone", 10, config)
    np.testing.assert_array_equal(s1, dr.sample_frames(jax.random.PRNGKey(5), 3, 10, config))
    assert not np.array_equal(s1, dr.sample_frames(6, "phone", 10, config))
    log_a = dr.interaction_log(jax.random.PRNGKey(2), config, num_epochs=20)
    log_b = dr.interaction_log(jax.random.PRNGKey(2), config, num_epochs=20)
    for x, y in zip(log_a, log_b):
        np.testing.assert_array_equal(x, y)


def test_driver_offsets_per_sequence(demo):
    """Each sequence (and each log) is one driver: its offsets are drawn once, differ across
    sequences and are what its frames show, in the first half of the sequence as in the second.

    Checked on the left hand's settled straight-driving frames (no travel), whose mean is the
    steady pose plus the stored offset; the tolerance is z * sd / sqrt(n_eff) with the AR(1)
    wobble's effective sample size n (1 - phi) / (1 + phi), Bonferroni over every comparison.
    """
    N, T = demo.behaviour.shape
    assert demo.offsets.shape == (N, 6, 7) and demo.offsets.dtype == np.float64
    assert len(np.unique(demo.offsets.reshape(N, -1), axis=0)) == N  # one driver each
    assert np.all(demo.offsets[:, :, 1:4] == demo.offsets[:, :1, 1:4])  # posture: shared
    P, _ = dr._pose_tables(CFG)
    phi = math.exp(-1.0 / (CFG.wobble_tau_s * CFG.frame_rate))
    sd = math.hypot(CFG.hand_wobble_std, CFG.rim_radius * CFG.steer_wobble_std, CFG.noise_std)
    z = stats.norm.isf(ALPHA / (2 * 3 * (2 * N + N * (N - 1) // 2)))
    epoch = np.arange(T) // CFG.epoch_frames
    halves = []
    for i in range(N):
        beh = demo.behaviour[i, ::CFG.epoch_frames]
        settled = np.r_[True, beh[1:] == beh[:-1]][epoch] & (demo.behaviour[i] == dr.STRAIGHT)
        frames = np.flatnonzero(settled & demo.mask[i])
        expected = dr._markers(P[dr.STRAIGHT] + demo.offsets[i, dr.STRAIGHT], CFG)[:3]
        for part in np.array_split(frames, 2):
            mean = demo.y[i, part, :3].astype(np.float64).mean(axis=0)
            se = sd * math.sqrt((1 + phi) / (1 - phi) / len(part))
            assert (np.abs(mean - expected) < z * se).all(), (i, mean, expected, z * se)
            halves.append((mean, se))
    # Different drivers: some pair of sequences shows a different left-hand posture.
    means = np.array([m for m, _ in halves[::2]])
    se = max(s for _, s in halves)
    gaps = np.abs(means[:, None] - means[None]).max(axis=-1)
    assert gaps.max() > z * math.sqrt(2) * se
    # A log is one driver too: its own offsets, drawn once, different for another key.
    log = dr.interaction_log(jax.random.PRNGKey(5), CFG, num_epochs=40)
    other = dr.interaction_log(jax.random.PRNGKey(6), CFG, num_epochs=40, with_frames=False)
    assert log.offsets.shape == (6, 7) and not np.array_equal(log.offsets, other.offsets)
    np.testing.assert_array_equal(
        log.offsets, dr.interaction_log(jax.random.PRNGKey(5), CFG, num_epochs=40,
                                        with_frames=False).offsets)
    # The clean profile has none.
    assert not dr.interaction_log(0, CLEAN, num_epochs=5).offsets.any()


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
    """Exact mean and variance per coordinate of the steady-state frame law (population of
    drivers: offsets independent of the wobble, a fresh driver per frame).

    theta ~ N(theta0, s^2): E sin = sin(theta0) e^{-s^2/2}, E cos = cos(theta0) e^{-s^2/2},
    Var sin = (1 - e^{-2 s^2} cos 2 theta0) / 2 - (E sin)^2, Var cos likewise with +; s^2 adds
    the wobble, the posture offset and (turns) the turn-amplitude spread. The hands add their
    offsets' variances; the resting right hand (straight) is a Bernoulli(one_hand_prob) shift.
    """
    P, W = dr._pose_tables(config)
    spread = np.asarray(config.driver_offset_std)
    th0 = P[behaviour, 0]
    s2 = W[behaviour, 0] ** 2 + spread[0] ** 2
    if behaviour in (dr.TURN_LEFT, dr.TURN_RIGHT):
        s2 += config.turn_offset_std ** 2
    hub = np.asarray(config.hub)

    def rim_moments(offset, radius):
        a = th0 + offset
        es, ec = np.sin(a) * np.exp(-s2 / 2), np.cos(a) * np.exp(-s2 / 2)
        vs = (1 - np.exp(-2 * s2) * np.cos(2 * a)) / 2 - es**2
        vc = (1 + np.exp(-2 * s2) * np.cos(2 * a)) / 2 - ec**2
        return hub + radius * np.array([0, es, ec]), radius**2 * np.array([0, vs, vc])

    m_l, v_l = rim_moments(np.pi / 2, config.rim_radius)
    m_r, v_r = rim_moments(-np.pi / 2, config.rim_radius)
    m_w, v_w = rim_moments(0.0, config.wheel_marker_radius)
    m_r, v_r = m_r + P[behaviour, 4:7], v_r + W[behaviour, 4:7] ** 2 + spread[4:7] ** 2
    if behaviour in dr.DISTRACTIONS:
        v_r = v_r + config.target_offset_std ** 2
    if behaviour == dr.STRAIGHT:
        p = config.one_hand_prob
        shift = np.asarray(config.rest_target) - (hub + config.rim_radius * np.array([0, -1, 0]))
        m_r = m_r + p * shift
        v_r = v_r + p * config.target_offset_std ** 2 + p * (1 - p) * shift ** 2
    mean = np.r_[m_l + P[behaviour, 1:4], m_r, m_w]
    var = np.r_[v_l + W[behaviour, 1:4] ** 2 + spread[1:4] ** 2, v_r, v_w]
    return mean, var + config.noise_std**2


@pytest.mark.parametrize("config", [CFG, CLEAN], ids=["default", "clean"])
@pytest.mark.parametrize("behaviour", range(6))
def test_sample_frames_moments(behaviour, config, x64):
    n = 40000
    x = dr.sample_frames(jax.random.PRNGKey(behaviour), behaviour, n, config)
    assert x.shape == (n, 9) and x.dtype == np.float64
    mean, var = _analytic_moments(behaviour, config)
    # Nine means and nine variances, Bonferroni over the 18 at ALPHA. The variance's standard
    # error comes from the sample's fourth central moment: with one-handed drivers the
    # straight-driving law is a mixture, not Gaussian.
    z_crit = stats.norm.isf(ALPHA / 36)
    se_mean = np.sqrt(var / n)
    assert (np.abs(x.mean(axis=0) - mean) < z_crit * se_mean).all()
    centred = x - x.mean(axis=0)
    se_var = np.sqrt(((centred**4).mean(axis=0) - centred.var(axis=0) ** 2) / n)
    assert (np.abs(x.var(axis=0, ddof=1) - var) < z_crit * se_var).all()


def test_oracle_confusion_default_overlaps_clean_separates(default_gaussians,
                                                           clean_gaussians):
    """The frame-level confusion matrix of the oracle Gaussian ML decoder (one Gaussian per
    behaviour fitted to true-labelled `sample_frames`, `inference.observation.ml_decode` on
    fresh ones): at the default the observation problem is real (some diagonal entry below
    0.97, none below 0.75, each beyond z binomial standard errors), in the clean profile it is
    the identity up to 1%."""
    n = 5000
    z = stats.norm.isf(ALPHA / 12)
    for config, (means, covs) in ((CFG, default_gaussians), (CLEAN, clean_gaussians)):
        C = np.zeros((6, 6))
        for b in range(6):
            y = dr.sample_frames(jax.random.PRNGKey(300 + b), b, n, config)
            decoded = np.asarray(ml_decode(y, means.astype(y.dtype), covs.astype(y.dtype)))
            assert not np.any(decoded == MISSING)
            C[b] = np.bincount(decoded, minlength=6) / n
        diag = np.diag(C)
        se = np.sqrt(diag * (1 - diag) / n)
        if config is CFG:
            k = diag.argmin()
            assert diag[k] + z * se[k] < 0.97, C
            assert (diag - z * se > 0.75).all(), C
            assert C.sum() - diag.sum() > 6 * 0.02  # off-diagonal mass, not one stray entry
        else:
            assert (diag >= 0.99).all(), C


def test_behaviours_distinguishable_nearest_mean(clean_gaussians):
    """Design goal of the clean profile: a nearest-class-mean classifier on fresh steady-state
    frames beats 95%."""
    means, _ = clean_gaussians
    correct = 0
    for b in range(6):
        x = dr.sample_frames(jax.random.PRNGKey(200 + b), b, 5000, CLEAN)
        pred = ((x[:, None, :] - means[None]) ** 2).sum(-1).argmin(-1)
        correct += (pred == b).sum()
    assert correct / (6 * 5000) > 0.95


def test_demonstration_frames_decode_to_true_behaviour(clean_demo, clean_gaussians):
    """Clean profile: frame-wise Gaussian ML decoding of the demonstrations (no temporal
    smoothing) already meets the downstream target Hamming <= 0.05: travel frames are few and
    poses distinct."""
    means, covs = clean_gaussians
    y = clean_demo.y[clean_demo.mask].astype(np.float64)
    truth = clean_demo.behaviour[clean_demo.mask]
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


def test_calibration_script_fills_every_stratum_after_its_lead_in():
    from models.driving import calibration_script

    for lead_in in (0, 7):
        b = calibration_script(np.random.default_rng(lead_in), 12, lead_in=lead_in)
        switch = np.r_[False, b[1:] != b[:-1]]
        counts = np.zeros((6, 2), int)
        np.add.at(counts, (b[lead_in:], switch[lead_in:].astype(int)), 1)
        assert counts.min() >= 12 and len(b) > lead_in
