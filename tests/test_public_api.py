"""The public interface (README "Layout") imports, and its shape annotations resolve."""

import importlib
import inspect
import typing

import pytest

PUBLIC = {
    "inference.hmm": ["forward_filter", "frame_log_marginals", "ffbs", "viterbi",
                      "smoothed_marginals"],
    "models.bphmm": ["BPHMMConfig", "bphmm_model"],
    "inference.gibbs": ["BPHMMGibbs", "BPHMMResult", "fit_bphmm", "normalised_hamming",
                        "relabel_first_appearance"],
    "inference.fitted": ["decode", "log_predictive", "pointwise_log_likelihood",
                         "save_result", "load_result", "paired_difference"],
    "inference.observation": ["ml_decode", "observation_matrix", "MISSING"],
    "inference.pac": ["required_samples", "confidence_halfwidth", "count_transitions",
                      "estimate_transitions", "plan_samples"],
    "inference.segmentation": ["normalised_hamming", "label_states", "mean_dwell",
                               "match_labels", "decode_epochs"],
    "models.pomdp": ["POMDP", "to_cassandra", "from_cassandra", "relabel_product_states"],
    "models.validation": ["check_int", "check_finite", "check_stochastic", "is_concrete"],
    "inference.planning": ["evaluate_policy", "enumerate_policies", "optimal_policy",
                           "optimal_value"],
}


@pytest.mark.parametrize("module", sorted(PUBLIC))
def test_public_names_import_and_annotations_resolve(module):
    mod = importlib.import_module(module)
    for name in PUBLIC[module]:
        obj = getattr(mod, name)
        if inspect.isfunction(obj):
            # jaxtyping shapes are strings under `from __future__ import annotations`: they must
            # still evaluate (a typo in a type name would only show up for a type checker).
            typing.get_type_hints(obj)
    if hasattr(mod, "__all__"):
        missing = [n for n in mod.__all__ if not hasattr(mod, n)]
        assert not missing, f"{module}.__all__ lists names it does not define: {missing}"
