"""The coverage study (experiments/certificate_coverage.py) at its tiny scale: outputs, the
certificate's implication in every repetition, and same seed same numbers. Its statistical
claim (coverage >= the stated level over >= 200 repetitions) is measured by `make reproduce`;
tests/test_certificate.py checks each set's coverage by simulation."""

import json

import pytest

from experiments import certificate_coverage


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("coverage")
    return certificate_coverage.run(scale="tiny", seed=0, out_dir=out), out


def test_outputs_and_summary(tiny_study):
    data, out = tiny_study
    assert (out / "certificate_coverage.png").exists()
    saved = json.loads((out / "certificate_coverage.json").read_text())
    assert saved["sizes"] == list(certificate_coverage.SCALES["tiny"]["sizes"])
    for size in data["sizes"]:
        summary = data["results"][str(size)]["summary"]
        assert summary["repetitions"] == certificate_coverage.SCALES["tiny"]["reps"]
        for name in ("sound", "naive"):
            lo, hi = summary[name]["coverage_interval"]
            assert 0 <= lo <= summary[name]["coverage"] <= hi <= 1


def test_every_repetition_holds_when_its_sets_hold(tiny_study):
    """If the true T and E lie in a certificate's sets, its claims must hold (the guarantee's
    deterministic half; the probability of the premises is what the study measures)."""
    data, _ = tiny_study
    for size in data["sizes"]:
        for row in data["results"][str(size)]["repetitions"]:
            for name in ("sound", "naive"):
                cert = row[name]
                assert cert["value_lower"] <= cert["value_upper"] + 1e-9
                if cert["T_inside_set"] and cert["E_inside_set"]:
                    assert cert["contains_V_f"] and cert["bounds_loss"]


def test_same_seed_same_numbers(tiny_study, tmp_path, monkeypatch):
    data, _ = tiny_study
    small = dict(certificate_coverage.SCALES["tiny"], reps=2, sizes=(400,))
    monkeypatch.setitem(certificate_coverage.SCALES, "tiny", small)
    again = certificate_coverage.run(scale="tiny", seed=0, out_dir=tmp_path)
    first = data["results"]["400"]["repetitions"][:2]
    assert json.loads(json.dumps(again["results"]["400"]["repetitions"])) == \
        json.loads(json.dumps(first))


@pytest.mark.slow
def test_workers_do_not_change_the_numbers(tmp_path, monkeypatch):
    small = dict(certificate_coverage.SCALES["tiny"], reps=certificate_coverage.CHUNK + 2,
                 sizes=(400,))
    monkeypatch.setitem(certificate_coverage.SCALES, "tiny", small)
    one = certificate_coverage.run(scale="tiny", out_dir=tmp_path / "one", workers=1)
    two = certificate_coverage.run(scale="tiny", out_dir=tmp_path / "two", workers=2)
    assert json.loads(json.dumps(one["results"])) == json.loads(json.dumps(two["results"]))


def test_the_study_measures_what_it_claims(tiny_study):
    """The larger tiny size is decoded by simulation, the smaller from frames with the
    simulation beside it; each repetition's E truth is its own driver's, and the errors'
    autocorrelation is reported."""
    data, _ = tiny_study
    small, large = (data["results"][str(n)]["summary"] for n in data["sizes"])
    assert not small["decodes_simulated"] and large["decodes_simulated"]
    assert set(small["simulation_check"]) == {"decoded_errors", "simulated_errors"}
    assert "simulation_check" not in large
    for summary in (small, large):
        assert -1 <= summary["error_autocorrelation"] <= 1
        for name in ("sound", "naive"):
            assert summary[name]["median_width"] >= 0 and "median_loss_bound" in summary[name]


def test_simulated_decodes_follow_the_confusion_of_their_stratum():
    import numpy as np

    rng = np.random.default_rng(0)
    confusion = np.zeros((2, 3, 3))
    confusion[0] = np.eye(3)  # held epochs: always right
    confusion[1] = [[0, 1, 0], [0, 0, 1], [1, 0, 0]]  # switch epochs: always the next label
    behaviour = rng.integers(3, size=5000)
    decoded = certificate_coverage.simulated_decodes(rng, behaviour, confusion)
    switch = np.r_[False, behaviour[1:] != behaviour[:-1]]
    assert np.array_equal(decoded[~switch], behaviour[~switch])
    assert np.array_equal(decoded[switch], (behaviour[switch] + 1) % 3)
    half = np.full((2, 3, 3), 0.0)
    half[:, :, 0] = half[:, :, 1] = 0.5
    got = certificate_coverage.simulated_decodes(rng, behaviour, half)
    assert abs(np.mean(got == 0) - 0.5) < 4 * np.sqrt(0.25 / behaviour.size)
