"""The experiment layer: registry, runner, the model figures and the end-to-end pipeline (tiny)."""

import importlib
import json

import jax
import numpy as np
import pytest

from experiments import pipeline, reproduce
from inference import pipeline as library

PAPER_FIGURES = {
    "framework", "trajectories", "graphical_model", "segmentation", "mcmc_diagnostics",
    "observation", "chernoff_73777", "theorem1", "theorem2", "policy_tree", "pipeline", "testbed",
}


def test_registry_covers_every_paper_figure():
    outputs = set()
    for name in reproduce.EXPERIMENTS:
        module = importlib.import_module(f"experiments.{name}")
        assert callable(module.run) and callable(module.main)
        outputs.update(module.OUTPUTS)
    assert PAPER_FIGURES <= outputs


def test_runner_skips_what_is_up_to_date(tmp_path, capsys):
    args = ["--scale", "tiny", "--out-dir", str(tmp_path), "--only", "chernoff_73777"]
    reproduce.main(args)
    first = json.loads((tmp_path / "chernoff_73777.json").read_text())
    reproduce.main(args)
    assert "up to date, skipped" in capsys.readouterr().out
    reproduce.main(args + ["--force"])
    assert "skipped" not in capsys.readouterr().out
    # Same seed, same numbers.
    assert json.loads((tmp_path / "chernoff_73777.json").read_text()) == first


def test_runner_keeps_compiled_code_where_the_user_says(monkeypatch, tmp_path):
    from experiments import common

    assert common.compilation_cache_dir({"JAX_COMPILATION_CACHE_DIR": "/x/jc"}) == "/x/jc"
    assert common.compilation_cache_dir({}) == str(common.ROOT / ".jax-cache")
    # Every experiment's command line (they all parse through common.parse_args) uses it too.
    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path))
    try:
        common.parse_args("an experiment", ["--scale", "tiny"])
        assert jax.config.jax_compilation_cache_dir == str(tmp_path)
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_model_figures(tmp_path):
    from experiments import fig_model

    fig_model.run(scale="tiny", out_dir=tmp_path)
    framework = json.loads((tmp_path / "framework.json").read_text())
    assert [s["function"] for s in framework["stages"]] == [
        s["function"] for s in library.STAGES]
    graph = json.loads((tmp_path / "graphical_model.json").read_text())
    assert {"features", "feature_weights", "transition_weights", "states"} <= set(graph["sites"])
    # The states depend on the features and the transition weights, as in the paper's Fig. 3.
    assert {"features", "transition_weights"} <= set(graph["dependencies"]["states"])
    for name in ("framework", "graphical_model"):
        assert (tmp_path / f"{name}.png").stat().st_size > 0


def test_labels_file_round_trip_and_errors(tmp_path):
    behaviours = ("a", "b", "c")
    path = tmp_path / "labels.json"
    path.write_text(json.dumps({"labels": {"0": "c", "1": "a"}}))
    np.testing.assert_array_equal(library.load_labels(path, [0, 1], behaviours), [2, 0])
    np.testing.assert_array_equal(library.load_labels(path, [1, 0], behaviours), [0, 2])
    with pytest.raises(ValueError, match=r"no label for learned state\(s\) \[4\]"):
        library.load_labels(path, [0, 1, 4], behaviours)
    with pytest.raises(ValueError, match="not one of the persistent states"):
        library.load_labels(path, [0], behaviours)
    path.write_text(json.dumps({"labels": {"0": "zebra"}}))
    with pytest.raises(ValueError, match="'zebra'"):
        library.load_labels(path, [0], behaviours)


def test_driver_adapted_means_come_from_held_annotated_frames_only():
    """Each state's mean is the driver's mean frame over the epochs that hold its behaviour
    (not the epoch a switch enters, nor a missing frame) and its covariance theirs shrunk
    towards the learned one; too few frames keep the learned Gaussian; and the adapted decoder
    gets right the epochs the learned one gets wrong."""
    from inference.segmentation import decode_epochs
    from models.emissions import GaussianParams

    rng = np.random.default_rng(0)
    learned = GaussianParams(np.array([[0.0, 0.0], [2.0, 0.0], [9.0, 9.0]]),
                             np.stack([np.eye(2) * 0.25] * 3))
    labels = np.array([1, 0, 2])  # state k carries behaviour labels[k]
    behaviour = np.array([0, 0, 0, 1, 1, 1, 0, 0, 2])  # epochs of 5 frames
    driver = {0: np.array([0.3, 0.4]), 1: np.array([-1.5, -0.5]), 2: np.array([9.0, 9.0])}
    frames = np.stack([driver[b] + 0.05 * rng.standard_normal((5, 2)) for b in behaviour])
    frames[3] = 50.0  # the switch into behaviour 1: travel, not its pose
    mask = np.ones((len(behaviour), 5), bool)
    mask[4, :2] = False
    frames[4, :2] = np.nan  # missing frames are NaN; the mask leaves them out
    got = library.driver_adapted_gaussians(frames, mask, behaviour, learned, labels,
                                            min_frames=3)
    hold0 = frames[[1, 2, 7]].reshape(-1, 2)  # behaviour 0 held in epochs 1, 2 and 7
    hold1 = np.concatenate([frames[4, 2:], frames[5]])
    np.testing.assert_allclose(got.mean[1], hold0.mean(0), rtol=1e-12)
    np.testing.assert_allclose(got.mean[0], hold1.mean(0), rtol=1e-12)
    np.testing.assert_array_equal(got.mean[2], learned.mean[2])  # its one epoch enters it
    np.testing.assert_array_equal(got.cov[2], learned.cov[2])
    for k, x in ((1, hold0), (0, hold1)):  # covariance shrunk towards the learned one
        n, centred = len(x), x - x.mean(0)
        np.testing.assert_allclose(got.cov[k], (centred.T @ centred + 100.0 * learned.cov[k])
                                   / (n + 100.0), rtol=1e-12)
    # The learned means decode this driver's behaviour-0 pose as state 0 (behaviour 1).
    held = [1, 2, 5, 7]
    before = labels[decode_epochs(frames, mask, learned, rule="sum")][held]
    after = labels[decode_epochs(frames, mask, got, rule="sum")][held]
    np.testing.assert_array_equal(before, [1, 1, 1, 1])
    np.testing.assert_array_equal(after, behaviour[held])


def test_session_stage_bounds_the_decoder_on_the_calibration_epochs_it_did_not_adapt_on():
    """The first adapt_epochs of the calibration adapt the decoder; its confusions are bounded
    on the rest of the calibration only, per stratum (held / switch), with the adapted
    decoder, which then decodes the log epoch by epoch; adapt_epochs 0 keeps the learned
    Gaussians; adapt_epochs past the calibration is refused by name."""
    from experiments import certificate_coverage
    from inference import certificate
    from inference.segmentation import decode_epochs
    from models import driving

    config = driving.TestbedConfig()
    standardiser, learned = certificate_coverage.fixed_model(jax.random.PRNGKey(0), config, 500)
    nb = len(driving.BEHAVIOURS)
    labels = np.arange(nb)
    log = driving.interaction_log(jax.random.PRNGKey(4), config, 200)
    cal = driving.calibration_session(jax.random.PRNGKey(5), log.offsets, 20, config,
                                      lead_in=150)
    assert np.all(np.bincount(cal.behaviour[150:] * 2 + cal.switch[150:],
                              minlength=2 * nb) >= 20)
    frames = standardiser.transform(cal.frames)
    budget = certificate.split_budget(0.05)

    def stage(adapt):
        return library.session_stage(log, cal, standardiser, learned, labels, nb,
                                      config.num_lanes, 2, len(driving.ACTIONS), budget,
                                      adapt_epochs=adapt)

    adapted = library.driver_adapted_gaussians(frames[:150], cal.mask[:150],
                                                cal.behaviour[:150], learned, labels)
    log_frames = standardiser.transform(log.frames)
    for adapt, params in ((150, adapted), (0, learned)):
        got = stage(adapt)
        np.testing.assert_array_equal(
            got["decoded"], decode_epochs(log_frames, log.mask, params, rule=library.EPOCH_RULE))
        want = decode_epochs(frames[adapt:], cal.mask[adapt:], params, rule=library.EPOCH_RULE)
        ok = want >= 0
        assert got["adapted_epochs"] == adapt
        assert got["calibration_errors"] == np.sum(want[ok] != cal.behaviour[adapt:][ok])
        assert got["bounds"].trials.sum() == ok.sum()
        np.testing.assert_array_equal(
            got["bounds"].trials[1], np.bincount(cal.behaviour[adapt:][ok & cal.switch[adapt:]],
                                                 minlength=nb))
    with pytest.raises(ValueError, match="adapt_epochs"):
        stage(len(cal.behaviour))


def test_observation_calibration_uses_each_epochs_last_frame_only_when_observed():
    """One observation per calibration epoch: its last frame through the ML rule; an epoch whose
    last frame is missing is left out (the last *observed* frame can be travel, A3)."""
    from experiments import certificate_coverage
    from inference.observation import ml_decode
    from inference.pipeline.session import last_frame_observations
    from models import driving

    config = driving.TestbedConfig()
    standardiser, params = certificate_coverage.fixed_model(jax.random.PRNGKey(0), config, 500)
    cal = driving.calibration_session(jax.random.PRNGKey(8), np.zeros((6, 7)), 5, config)
    frames = standardiser.transform(cal.frames)
    mask = cal.mask.copy()
    mask[3, -1] = False
    true, observed = last_frame_observations(frames, mask, cal.behaviour, params, np.arange(6))
    keep = mask[:, -1]
    assert len(true) == keep.sum() and 3 not in np.flatnonzero(keep)
    np.testing.assert_array_equal(true, cal.behaviour[keep])
    np.testing.assert_array_equal(
        observed, np.asarray(ml_decode(frames[keep, -1], params.mean, params.cov)))


def test_epoch_end_rule_decodes_each_epoch_from_its_own_frames():
    """rule "epoch_end": changing one epoch's frames changes no other epoch's decode."""
    from experiments import certificate_coverage
    from inference.segmentation import decode_epochs
    from models import driving

    config = driving.TestbedConfig()
    standardiser, params = certificate_coverage.fixed_model(jax.random.PRNGKey(0), config, 500)
    log = driving.interaction_log(jax.random.PRNGKey(6), config, 60)
    frames = standardiser.transform(log.frames)
    base = decode_epochs(frames, log.mask, params, rule="epoch_end")
    other = frames.copy()
    other[30] = other[31]
    moved = decode_epochs(other, log.mask, params, rule="epoch_end")
    keep = np.arange(len(base)) != 30
    np.testing.assert_array_equal(base[keep], moved[keep])
    mask = log.mask.copy()
    mask[10] = False  # an epoch without frames is MISSING, its neighbours unchanged
    hidden = decode_epochs(frames, mask, params, rule="epoch_end")
    assert hidden[10] == -1 and np.array_equal(np.delete(hidden, 10), np.delete(base, 10))


def test_calibration_epochs_needed_reaches_the_bound():
    from inference.certificate import _cp_upper

    n = library.calibration_epochs_needed(0.01, 0.03, 0.01, num_bounds=12)
    assert _cp_upper(np.ceil(0.01 * n), n, 0.01 / 12) <= 0.03
    assert _cp_upper(np.ceil(0.01 * (n - 1)), n - 1, 0.01 / 12) > 0.03
    with pytest.raises(ValueError, match="error_rate"):
        library.calibration_epochs_needed(0.05, 0.03, 0.01)


@pytest.fixture(scope="module")
def tiny_pipeline(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline")
    return pipeline.run(scale="tiny", seed=0, out_dir=out), out


def test_pipeline_report_invariants(tiny_pipeline):
    report, out = tiny_pipeline
    for name in ("segmentation", "mcmc_diagnostics", "pipeline"):
        assert (out / f"{name}.png").exists()
        assert json.loads((out / f"{name}.json").read_text())
    assert 0.0 <= report["hamming"] <= 1.0
    assert report["learned_num_states"] >= 1
    assert abs(sum(report["num_states_posterior"].values()) - 1) < 1e-9
    # The point-based bounds bracket the optimum, which no policy can beat.
    assert report["V_g_true_lower"] <= report["V_g_true_upper"] + 1e-9
    assert report["V_f_true"] <= report["V_g_true_upper"] + 1e-9
    assert 0.0 <= report["loss_lower"] <= report["loss_upper"]
    for name in ("certificate", "naive_certificate"):
        cert = report[name]
        assert cert["value_lower"] <= cert["value_upper"]
        assert cert["optimal_upper"] >= cert["value_upper"] - 1e-6
    # The naive set is built around the learned model, so it holds the planned value.
    naive = report["naive_certificate"]
    assert naive["value_lower"] - 1e-6 <= report["V_f_learned_model"] \
        <= naive["value_upper"] + 1e-6
    assert naive["optimal_upper"] >= report["V_learned_model_upper"] - 1e-6
    E = np.asarray(report["observation"]["E_learned"])
    assert E.shape == (report["true_num_states"],) * 2
    assert np.allclose(E.sum(axis=1), 1.0)
    mcmc = json.loads((out / "mcmc_diagnostics.json").read_text())
    assert mcmc["num_chains"] >= 2 and set(mcmc["rhat"]) >= {"num_active_states"}
    # The persistent states' convergence, over every chain's draws, beside the nuisance.
    persistent = mcmc["persistent"]
    assert set(persistent) >= {"reference", "H_P", "K_P", "jaccard", "co_assignment_agreement"}
    assert persistent["num_chains"] == mcmc["num_chains"]
    assert set(persistent["H_P"]) >= {"rhat", "ess_bulk", "ess_tail", "chain_means"}
    assert mcmc["truncation"]["num_features"] == library.scale_settings("tiny")["num_features"]
    # c chosen from the data, the evidence recorded.
    selection = report["sequence_effects_selection"]
    assert selection["method"] == "leave-one-demonstrator-out held-out log predictive"
    assert report["sequence_effects"] == selection["choice"] in selection["candidates"]
    labels = json.loads((out / "pipeline_labels.json").read_text())["labels"]
    assert len(labels) == report["learned_num_states"]
    assert report["learned_num_states"] + len(report["transient_states"]) == \
        report["bphmm_num_states"]


def test_pipeline_certificate_states_its_level_and_holds_when_its_sets_do(tiny_pipeline):
    """The certificate reports one overall confidence (the union bound over its ingredients);
    whenever the true T and E lie in its sets (the testbed can check), the interval must contain
    V^f of the planned policy on the true model and the loss bound must hold (exact-model
    checks of the same implication are in tests/test_robust.py)."""
    report, _ = tiny_pipeline
    cert = report["certificate"]
    assert cert["confidence"] == pytest.approx(report["delta"])
    assert sum(cert["budget"].values()) == pytest.approx(1 - report["delta"])
    assert cert["planner_gap"] >= 0
    assert 0 <= cert["decoder_error_upper"] <= 1
    # The calibration's lead-in adapts the decoder (test_session_stage_bounds_... checks how),
    # and every stratum has its epochs.
    assert cert["decoder_adapted_on_epochs"] == library.scale_settings("tiny")["adapt_epochs"]
    per_stratum = library.scale_settings("tiny")["calibration_per_stratum"]
    for stratum in ("held", "switch"):
        assert min(report["calibration_epochs_per_stratum"][stratum]) >= 0.9 * per_stratum
    assert "certificate_premises_hold" not in report
    checks = report["truth_checks"]
    if checks["T_inside_set"] and checks["E_inside_set"]:
        assert checks["V_f_inside_certificate"]
        assert checks["loss_within_certificate"]


# Slow tier (test budget: the default run neared CI's 15 minutes): `make reproduce` runs the
# experiment at its default scale, and experiments/readme_results.py reads its JSON.
@pytest.mark.slow
def test_model_comparison_ranks_variants_with_standard_errors(tmp_path):
    from experiments import model_comparison

    names = ("Gaussian L=8", "AR(1) L=8")
    report = model_comparison.run(scale="tiny", out_dir=tmp_path, only=names)
    assert (tmp_path / "model_comparison.png").stat().st_size > 0
    saved = json.loads((tmp_path / "model_comparison.json").read_text())
    assert sorted(saved["variants"]) == sorted(names)
    assert sorted(report["heldout_ranking"]) == sorted(names)
    assert sorted(report["loo_ranking"]) == sorted(names)
    rows = report["variants"]
    best = report["heldout_ranking"][0]
    assert rows[best]["heldout_diff_to_best"] == 0.0
    for name in names:
        row = rows[name]
        assert np.isfinite(row["heldout_log_predictive"]) and row["heldout_log_predictive_se"] > 0
        assert row["heldout_diff_to_best"] <= 0.0
        assert 0.0 <= row["hamming_train"] <= 1.0 and 0.0 <= row["hamming_heldout"] <= 1.0
        assert np.isfinite(row["elpd_loo"]) and row["elpd_loo_se"] > 0
    other = report["heldout_ranking"][1]
    assert rows[other]["heldout_diff_se"] > 0
    # Both variants scored the same frames.
    np.testing.assert_array_equal(rows[names[0]]["heldout_frames"],
                                  rows[names[1]]["heldout_frames"])


def test_readme_results_table_is_rewritten_from_the_json(tiny_pipeline, tmp_path, monkeypatch):
    from experiments import certificate_coverage, readme_results

    report, out = tiny_pipeline
    monkeypatch.setitem(certificate_coverage.SCALES, "tiny", dict(
        certificate_coverage.SCALES["tiny"], reps=2, sizes=(400,)))
    certificate_coverage.run(scale="tiny", out_dir=out)
    readme = tmp_path / "README.md"
    before, after = "# title\n\ntext before\n", "\ntext after\n"
    readme.write_text(f"{before}{readme_results.START}\nold table\n{readme_results.END}{after}")
    readme_results.rewrite(readme, out)
    text = readme.read_text()
    assert text.startswith(before + readme_results.START) and text.endswith(
        readme_results.END + after)
    assert "old table" not in text
    assert f"**{report['hamming']:.3f}**" in text and "coverage study, 400 logged epochs" in text
    readme.write_text("no markers\n")
    with pytest.raises(ValueError, match="needs exactly one"):
        readme_results.rewrite(readme, out)
    readme.write_text(f"{readme_results.START}\n{readme_results.END}\n")
    with pytest.raises(FileNotFoundError, match="pipeline.json"):
        readme_results.rewrite(readme, tmp_path)
