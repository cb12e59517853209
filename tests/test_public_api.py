"""The public interface (README "Layout") imports, and its shape annotations resolve."""

import importlib
import inspect
import typing

import pytest

PUBLIC = {
    "inference.hmm": ["forward_filter", "frame_log_marginals", "ffbs", "viterbi",
                      "smoothed_marginals"],
    "models.bphmm": ["BPHMMConfig", "bphmm_model"],
    "inference.gibbs": ["BPHMMGibbs", "fit_bphmm"],
    "inference.result": ["BPHMMResult", "load_result", "LARGE_STATE_FRACTION"],
    "inference.fitted": ["decode", "log_predictive", "pointwise_log_likelihood",
                         "predictive_draws", "save_fit", "read_fit", "paired_difference"],
    "inference.collapsed": ["collapsed_log_posterior", "transition_log_marginal",
                            "feature_log_marginal", "transition_counts"],
    "inference.diagnostics": ["persistent_states", "persistent_diagnostics"],
    "inference.pipeline": ["learn_pomdp", "LearnedPOMDP", "SCALE_SETTINGS", "STAGES",
                           "fit_states", "session_stage", "certify_stage"],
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


def test_array_functions_run_under_jit():
    """Value checks are skipped for traced inputs, so the array functions can be jitted."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from inference import hmm
    from inference.observation import MISSING, ml_decode, ml_decode_ar
    from models.emissions import ARParams, GaussianParams, gaussian_log_likelihood

    means = jnp.asarray([[0.0, 0.0], [3.0, 3.0]])
    covs = jnp.broadcast_to(jnp.eye(2), (2, 2, 2))
    y = jnp.asarray([[0.1, -0.2], [2.9, 3.2], [jnp.nan, 0.0]])
    np.testing.assert_array_equal(jax.jit(ml_decode)(y, means, covs), [0, 1, MISSING])
    params = ARParams(jnp.zeros((2, 2, 3)).at[1, :, 2].set(3.0), covs)  # VAR(1) + bias
    decode_ar = jax.jit(lambda y, lags, p: ml_decode_ar(y, lags, p, bias=True))
    np.testing.assert_array_equal(decode_ar(y[:2], jnp.zeros((2, 1, 2)), params), [0, 1])
    mask = jnp.ones((1, 3), bool)
    ll = jax.jit(gaussian_log_likelihood)(GaussianParams(means, covs), jnp.nan_to_num(y)[None],
                                          mask)
    log_marginal, _ = jax.jit(hmm.forward_filter)(jnp.log(jnp.full(2, 0.5)),
                                                  jnp.log(jnp.full((2, 2), 0.5)), ll, mask)
    assert np.isfinite(np.asarray(log_marginal)).all()
