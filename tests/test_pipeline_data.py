"""The pipeline on recordings without truth (`--data`), end to end on a testbed recording (tiny)."""

import json

import jax
import numpy as np
import pytest

import inference.pipeline.recordings as recordings_stage
from experiments import pipeline
from inference.pipeline import SCALE_SETTINGS, learn_pomdp
from models import driving
from models.pomdp import from_cassandra
from models.recordings import make_recordings, save_recordings

SKIPPED = {"hamming", "V_f_true", "V_g_true", "true_T_E_comparison"}


def _recording(path, *, with_action=True):
    s = SCALE_SETTINGS["tiny"]
    na = len(driving.ACTIONS)
    demos = driving.demonstrations(jax.random.PRNGKey(3), driving.TestbedConfig(),
                                   s["num_sequences"], s["num_frames"],
                                   policy=np.full(na, 1.0 / na))
    rec = make_recordings(demos.y, demos.mask, columns=driving.COORDS, lane=demos.lane,
                          front=demos.front, action=demos.action if with_action else None,
                          label=demos.behaviour)
    return save_recordings(path, rec)


@pytest.fixture(scope="module")
def data_run(tmp_path_factory):
    """One tiny run with a rewards file; keeps the fit so other tests can skip refitting."""
    tmp = tmp_path_factory.mktemp("pipeline_data")
    data = _recording(tmp / "session.npz")
    real, fitted = recordings_stage.fit_states, {}
    real_select = recordings_stage.select_sequence_effects

    def keep(*args, **kwargs):
        fitted["states"] = real(*args, **kwargs)
        return fitted["states"]

    def keep_selection(key, y, mask, s):
        # The selection's own fits are tested in tests/test_experiments.py (tiny pipeline);
        # here one candidate, so the record's form is checked without refitting.
        fitted["selection"] = real_select(key, y, mask, {**s, "sequence_effects_candidates":
                                                         (0.2,)})
        return fitted["selection"]

    probe = tmp / "probe"
    monkeypatch = pytest.MonkeyPatch()
    monkeypatch.setattr(recordings_stage, "fit_states", keep)
    monkeypatch.setattr(recordings_stage, "select_sequence_effects", keep_selection)
    try:
        # First pass without --rewards only to learn the state names; it stops with the error
        # asking for a rewards file (the names state<k> are not the testbed's).
        with pytest.raises(ValueError, match="--rewards"):
            pipeline.main(["--data", str(data), "--scale", "tiny", "--out-dir",
                           str(probe)])
    finally:
        monkeypatch.undo()
    labels = json.loads((probe / "pipeline_labels.json").read_text())["labels"]
    rewards = tmp / "rewards.json"
    rewards.write_text(json.dumps({"behaviours": {
        name: {"clear": [0.0, -0.1, -0.5], "front": [-0.2, 0.3, 1.0]}
        for name in labels.values()}}))
    out = tmp / "out"
    monkeypatch = pytest.MonkeyPatch()
    monkeypatch.setattr(recordings_stage, "fit_states", lambda *a, **k: fitted["states"])
    monkeypatch.setattr(recordings_stage, "select_sequence_effects",
                        lambda *a, **k: fitted["selection"])
    try:
        pipeline.main(["--data", str(data), "--rewards", str(rewards), "--scale", "tiny",
                       "--out-dir", str(out)])
    finally:
        monkeypatch.undo()
    return {"data": data, "out": out, "tmp": tmp, "fitted": fitted["states"], "labels": labels,
            "selection": fitted["selection"]}


@pytest.fixture
def refit_free(monkeypatch, data_run):
    monkeypatch.setattr(recordings_stage, "fit_states", lambda *a, **k: data_run["fitted"])
    monkeypatch.setattr(recordings_stage, "select_sequence_effects",
                        lambda *a, **k: data_run["selection"])
    return data_run


def test_sequence_effects_chosen_from_held_out_recordings(data_run):
    report = json.loads((data_run["out"] / "pipeline_data.json").read_text())
    sel = report["sequence_effects_selection"]
    assert sel["method"] == "leave-one-demonstrator-out held-out log predictive"
    assert sel["candidates"] == [0.2] and sel["folds"] == 2
    best = int(np.argmax(sel["held_out_log_predictive"]))
    assert report["sequence_effects"] == sel["choice"] == sel["candidates"][best]
    assert sel["difference_to_choice"][best] == 0.0
    assert all(d <= 0.0 for d in sel["difference_to_choice"])
    # The convergence of the states the POMDP uses, and the truncation's flag.
    assert report["mcmc"]["persistent"]["num_chains"] == SCALE_SETTINGS["tiny"]["num_chains"]
    assert isinstance(report["truncation_saturated"], bool)


def test_report_lists_skipped_truth_stages(data_run):
    report = json.loads((data_run["out"] / "pipeline_data.json").read_text())
    assert SKIPPED <= {entry["stage"] for entry in report["skipped"]}
    assert all(entry["reason"] for entry in report["skipped"])
    assert "hamming" not in report and "V_f_true" not in report
    assert 1 <= report["num_lanes"] <= driving.TestbedConfig().num_lanes  # max lane + 1
    assert report["num_actions"] == len(driving.ACTIONS)
    assert report["decoded_epochs"] > 0 and report["num_transitions"] > 0
    assert (data_run["out"] / "segmentation_data.png").exists()


def test_pomdp_file_round_trips_to_the_reported_sizes(data_run):
    report = json.loads((data_run["out"] / "pipeline_data.json").read_text())
    pomdp, _ = from_cassandra((data_run["out"] / "pipeline_data.pomdp").read_text())
    sizes = report["pomdp"]
    assert (pomdp.num_states, pomdp.num_actions, pomdp.num_obs) == (
        sizes["num_states"], sizes["num_actions"], sizes["num_obs"])
    assert sizes["num_states"] == len(report["behaviours"]) * report["num_lanes"] * 2


def test_plan_and_certificate_are_ordered(data_run):
    report = json.loads((data_run["out"] / "pipeline_data.json").read_text())
    assert report["V_f_learned_model"] <= report["V_learned_model_upper"] + 1e-9
    naive = report["naive_certificate"]
    assert naive["value_lower"] <= naive["value_upper"] + 1e-9
    assert naive["value_lower"] <= naive["optimal_upper"] + 1e-9
    # Without labelled calibration the decoder's errors cannot be bounded: no certificate.
    assert report["certificate"] is None
    assert "certificate" in {entry["stage"] for entry in report["skipped"]}


def test_testbed_names_use_the_testbed_rewards(refit_free, tmp_path):
    labels = tmp_path / "labels.json"
    names = driving.BEHAVIOURS
    labels.write_text(json.dumps({"labels": {
        k: names[i % len(names)] for i, k in enumerate(refit_free["labels"])}}))
    report = pipeline.run_data(refit_free["data"], scale="tiny", labels_path=labels,
                               out_dir=tmp_path / "out")
    assert report["reward_source"].startswith("testbed")
    assert set(report["labels"]) <= set(names)
    assert not (tmp_path / "out" / "pipeline_labels.json").exists()


def _testbed_labels(path, state_ids):
    names = driving.BEHAVIOURS
    path.write_text(json.dumps({"behaviours": list(names), "labels": {
        k: names[i % len(names)] for i, k in enumerate(state_ids)}}))
    return path


def test_calibration_recording_gives_the_sound_certificate(refit_free, tmp_path):
    labels = _testbed_labels(tmp_path / "labels.json", refit_free["labels"])
    demos = driving.demonstrations(jax.random.PRNGKey(11), driving.TestbedConfig(), 1, 3000)
    calibration = save_recordings(tmp_path / "calibration.npz", make_recordings(
        demos.y, demos.mask, columns=driving.COORDS, label=demos.behaviour))
    report = pipeline.run_data(refit_free["data"], scale="tiny", labels_path=labels,
                               calibration_path=calibration, out_dir=tmp_path / "out")
    cert = report["certificate"]
    assert report["behaviours"] == list(driving.BEHAVIOURS)  # the file's order and set
    assert cert["confidence"] == pytest.approx(report["delta"])
    assert cert["value_lower"] <= cert["value_upper"] <= cert["optimal_upper"] + 1e-9
    summary = cert["calibration"]
    # One frame an epoch for E: each whole epoch's last frame, when observed.
    F = report["epoch_frames"]
    last = demos.mask[0, : 3000 // F * F].reshape(-1, F)[:, -1]
    assert summary["frames"] == int(last.sum())
    assert summary["epochs"] + summary["epochs_without_label"] == 3000 // report["epoch_frames"]
    assert 0 <= cert["decoder_error_upper"] <= 1
    assert "certificate" not in {entry["stage"] for entry in report["skipped"]}


def test_calibration_without_labels_is_a_clear_error(refit_free, tmp_path):
    labels = _testbed_labels(tmp_path / "labels.json", refit_free["labels"])
    demos = driving.demonstrations(jax.random.PRNGKey(12), driving.TestbedConfig(), 1, 600)
    calibration = save_recordings(tmp_path / "calibration.npz", make_recordings(
        demos.y, demos.mask, columns=driving.COORDS))
    with pytest.raises(ValueError, match="needs a label column"):
        pipeline.run_data(refit_free["data"], scale="tiny", labels_path=labels,
                          calibration_path=calibration, out_dir=tmp_path / "out")


def test_missing_action_column_is_a_clear_error(tmp_path):
    data = _recording(tmp_path / "no_action.csv", with_action=False)
    with pytest.raises(ValueError, match=r"missing: \['action'\]"):
        pipeline.main(["--data", str(data), "--scale", "tiny", "--out-dir", str(tmp_path)])


def test_labels_naming_an_unknown_state_is_the_existing_error(refit_free, tmp_path):
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps({"labels": {"9999": "straight"}}))
    with pytest.raises(ValueError, match="learned state 9999 is not one of the persistent"):
        pipeline.main(["--data", str(refit_free["data"]), "--labels", str(labels),
                       "--scale", "tiny", "--out-dir", str(tmp_path)])


def test_data_options_need_data(tmp_path):
    with pytest.raises(SystemExit, match="--rewards needs --data"):
        pipeline.main(["--rewards", str(tmp_path / "r.json"), "--scale", "tiny"])


def test_library_entry_point_takes_arrays_and_writes_nothing(refit_free, tmp_path, monkeypatch):
    """`learn_pomdp` on in-memory recordings and a rewards table: the same report as the
    command line's, the POMDP returned, no file written anywhere."""
    from models.recordings import load_recordings

    monkeypatch.chdir(tmp_path)
    rec = load_recordings(refit_free["data"], nan_policy="mask")
    rewards = json.loads((refit_free["tmp"] / "rewards.json").read_text())
    report, pomdp, extras = learn_pomdp(rec, rewards, scale="tiny")
    assert list(tmp_path.iterdir()) == []
    cli = json.loads((refit_free["out"] / "pipeline_data.json").read_text())
    assert report["data"] == "in-memory recordings" and report["reward_source"] == "given rewards"
    for key in ("V_f_learned_model", "V_learned_model_upper", "num_transitions",
                "median_visits", "decoded_epochs"):
        assert report[key] == cli[key], key
    assert pomdp.num_states == report["pomdp"]["num_states"]
    assert extras["labels_file"]["labels"] == refit_free["labels"]


def test_library_names_a_bad_in_memory_recording(tmp_path):
    from models.recordings import make_recordings

    y = np.zeros((1, 5, 2))
    y[0, 3, 1] = np.inf
    rec = make_recordings(y, lane=np.zeros((1, 5), int), front=np.zeros((1, 5), int),
                          action=np.zeros((1, 5), int))
    with pytest.raises(ValueError, match="in-memory recordings: sequence 0, frame 3"):
        learn_pomdp(rec, scale="tiny")


def test_one_recording_has_no_demonstrator_to_hold_out():
    from inference.pipeline import select_sequence_effects

    s = {**SCALE_SETTINGS["tiny"]}
    chosen, record = select_sequence_effects(None, np.zeros((1, 24, 2)), np.ones((1, 24), bool),
                                             s)
    assert chosen["sequence_effects"] is None and record["choice"] is None
    assert "one recording" in record["reason"]
    fixed, record = select_sequence_effects(None, None, None, {**s, "sequence_effects": 0.5})
    assert fixed["sequence_effects"] == 0.5 and record["method"] == "fixed by the scale settings"
