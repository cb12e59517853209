"""The pipeline's block averaging (`block_frames`): what the sampler sees, and the expansion of
its segmentation back to frames (`inference.pipeline.fit_states`), with a stand-in sampler."""

from types import SimpleNamespace

import numpy as np
import pytest

import inference.gibbs
from experiments import pipeline as pipeline_cli
from experiments.pipeline_plots import mcmc_diagnostics
from inference import pipeline


def _fake_sampler(monkeypatch, block_labels):
    """Replace fit_bphmm by one that records its inputs and returns `block_labels` [N, B]."""
    seen = {}

    def fake_fit(key, y, mask, config, num_warmup, num_samples, num_chains=1, **kwargs):
        seen.update(y=np.asarray(y), mask=np.asarray(mask), config=config)
        return SimpleNamespace(segmentation=np.asarray(block_labels, np.int32))

    monkeypatch.setattr(inference.gibbs, "fit_bphmm", fake_fit)
    return seen


def test_fit_states_fits_blocks_and_returns_frames(monkeypatch):
    # 2 sequences x 10 frames in blocks of 4: blocks {0..3}, {4..7}, {8, 9} (kept, partial).
    y = np.arange(20, dtype=np.float64).reshape(2, 10, 1)
    mask = np.ones((2, 10), bool)
    mask[1, 4:8] = False  # sequence 1's block 1 has no observed frame
    y[1, 4:8] = 0.0  # the pipeline zeroes masked frames
    seen = _fake_sampler(monkeypatch, [[0, 1, 1], [0, 0, 1]])
    s = {**pipeline.scale_settings("tiny", block_frames=4), "sequence_effects": 0.2}
    _, _, seg, num_ids, dwell, persistent = pipeline.fit_states(None, y, mask, s, 4)
    np.testing.assert_allclose(seen["y"][..., 0], [[1.5, 5.5, 8.5], [11.5, 0.0, 18.5]])
    np.testing.assert_array_equal(seen["mask"], [[True, True, True], [True, False, True]])
    np.testing.assert_array_equal(seg, [[0, 0, 0, 0, 1, 1, 1, 1, 1, 1],
                                        [0, 0, 0, 0, 0, 0, 0, 0, 1, 1]])
    assert num_ids == 2
    # Mean runs in frames over observed frames: state 0 runs of 4 and 4 (the masked frames of
    # sequence 1 are not counted), state 1 runs of 6 and 2.
    np.testing.assert_allclose(dwell, [4.0, 4.0])
    assert persistent.tolist() == [0, 1]  # epochs of 4 frames: both persist
    with pytest.raises(RuntimeError, match="no learned state persists"):
        pipeline.fit_states(None, y, mask, s, 5)  # epochs of 5 frames: neither


def test_block_frames_one_fits_the_frames(monkeypatch):
    y = np.random.default_rng(0).normal(size=(1, 7, 2))
    mask = np.ones((1, 7), bool)
    seen = _fake_sampler(monkeypatch, np.zeros((1, 7), int))
    s = {**pipeline.scale_settings("tiny", block_frames=1), "sequence_effects": 0.2}
    _, _, seg, _, dwell, persistent = pipeline.fit_states(None, y, mask, s, 7)
    np.testing.assert_array_equal(seen["y"], y)
    np.testing.assert_array_equal(seg, np.zeros((1, 7)))
    assert dwell.tolist() == [7.0] and persistent.tolist() == [0]


def test_a_rare_state_stays_out_of_the_persistent_states(monkeypatch):
    # State 1 holds one run of 2 of 300 frames: as long as an epoch, but under 1% of frames.
    labels = np.zeros((1, 300), int)
    labels[0, 100:102] = 1
    _fake_sampler(monkeypatch, labels)
    y = np.zeros((1, 300, 1))
    s = {**pipeline.scale_settings("tiny", block_frames=1), "sequence_effects": 0.2}
    _, _, _, _, dwell, persistent = pipeline.fit_states(None, y, np.ones((1, 300), bool), s, 2)
    assert dwell.tolist() == [149.0, 2.0] and persistent.tolist() == [0]
    assert pipeline.left_out_states(dwell, persistent).tolist() == [1]
    labels[0, 100:104] = 1  # 4 of 300 frames: over 1%, kept
    _, _, _, _, _, persistent = pipeline.fit_states(None, y, np.ones((1, 300), bool), s, 2)
    assert persistent.tolist() == [0, 1]


def test_new_driver_gaussians_by_hand():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(3, 40, 2))
    seg = np.zeros((3, 40), int)
    seg[:2, 20:] = 1
    seg[2, 35:] = 1  # recording 2: 5 frames of state 1 (< min_frames: left out of state 1)
    mask = np.ones((3, 40), bool)
    mask[0, :3] = False
    got = pipeline.new_driver_gaussians(y, mask, seg, [0, 1], min_frames=10)
    rec = {k: [y[i][mask[i] & (seg[i] == k)] for i in range(3)
               if np.sum(mask[i] & (seg[i] == k)) >= 10] for k in (0, 1)}
    assert [len(rec[0]), len(rec[1])] == [3, 2]
    means = {k: np.mean([f.mean(0) for f in rec[k]], 0) for k in (0, 1)}
    within = {k: sum((f - f.mean(0)).T @ (f - f.mean(0)) for f in rec[k])
              / sum(len(f) - 1 for f in rec[k]) for k in (0, 1)}
    dev = np.array([f.mean(0) - means[k] for k in (0, 1) for f in rec[k]])
    between = dev.T @ dev / (len(dev) - 2)
    np.testing.assert_allclose(got.mean, [means[0], means[1]])
    np.testing.assert_allclose(got.cov, [within[0] + between, within[1] + between], atol=1e-8)
    # A state no recording shows for min_frames frames: its frames pooled.
    short = pipeline.new_driver_gaussians(y, mask, seg, [1], min_frames=30)
    pooled = pipeline.state_gaussians(y, mask, seg, [1])
    np.testing.assert_allclose(short.mean, pooled.mean)
    np.testing.assert_allclose(short.cov, pooled.cov, atol=1e-8)
    with pytest.raises(ValueError, match="state 7 has 0 observed frame"):
        pipeline.new_driver_gaussians(y, mask, seg, [0, 7])


def test_new_driver_gaussians_recover_a_random_effects_law():
    """Recordings = drivers: frame = state mean + driver offset (shared law) + noise."""
    rng = np.random.default_rng(1)
    R, K, n, D = 40, 3, 400, 2
    mu = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    within_sd = np.array([[0.3, 0.5], [0.6, 0.2], [0.4, 0.4]])
    between_sd = np.array([1.0, 0.5])
    offsets = rng.normal(size=(R, K, D)) * between_sd
    y = mu[None, :, None] + offsets[:, :, None] + rng.normal(size=(R, K, n, D)) * \
        within_sd[None, :, None]
    y = y.reshape(R, K * n, D)
    seg = np.repeat(np.arange(K), n)[None].repeat(R, 0)
    got = pipeline.new_driver_gaussians(y, np.ones(seg.shape, bool), seg, range(K))
    # Tolerances: 4 standard errors. Means: sd between / sqrt(R); the between variance
    # estimate has (R K - K) degrees of freedom, the within ones R (n - 1).
    np.testing.assert_allclose(got.mean, mu, atol=4 * between_sd.max() / np.sqrt(R))
    var = np.diagonal(got.cov, axis1=1, axis2=2)
    truth = within_sd**2 + between_sd**2
    se = np.sqrt(2 / (R * K - K)) * between_sd**2 + np.sqrt(2 / (R * (n - 1))) * within_sd**2
    assert np.all(np.abs(var - truth) < 4 * se), (var, truth)


def test_block_frames_setting_and_option_are_validated():
    for scale, s in pipeline.SCALE_SETTINGS.items():
        assert isinstance(s["block_frames"], int) and s["block_frames"] >= 1, scale
    before = pipeline.SCALE_SETTINGS["default"]["block_frames"]
    assert pipeline.scale_settings("default", 7)["block_frames"] == 7
    assert pipeline.SCALE_SETTINGS["default"]["block_frames"] == before  # a copy was changed
    with pytest.raises(ValueError, match="block_frames must be >= 1"):
        pipeline.scale_settings("tiny", 0)
    with pytest.raises(TypeError, match="block_frames must be an integer"):
        pipeline.scale_settings("tiny", 2.5)
    with pytest.raises(ValueError, match="block_frames must be >= 1"):
        pipeline_cli.main(["--scale", "tiny", "--block-frames", "0"])


def test_mcmc_diagnostics_plots_statistics_the_chains_hold_constant():
    """Chains that agree (as on block averages) give statistics with one value everywhere, or
    one value in some chain: the figure is drawn without density warnings (errors here)."""
    import arviz as az
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    C, M = 3, 20
    stats = {"num_active_states": np.full((C, M), 11),  # constant everywhere
             "obs_log_lik": rng.normal(size=(C, M)),  # varying
             "hamming_to_point": np.r_[np.zeros((1, M)), rng.random((C - 1, M))],  # one chain
             "num_shared_features": rng.integers(5, 7, (C, M)),
             "num_large_states": np.full((C, M), 6)}
    fit = SimpleNamespace(idata=az.from_dict(sample_stats=stats),
                          diagnostics={"rhat": dict.fromkeys(stats, 1.0),
                                       "ess_bulk": dict.fromkeys(stats, 10.0)})
    fig, _ = mcmc_diagnostics(fit)
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert "num_active_states = 11 in every draw of every chain" in texts
    plt.close(fig)
