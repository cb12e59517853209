"""Emission families of the BP-HMM and BP-AR-HMM, with their conjugate priors.

Two families, shared by every sequence and indexed by the state ``k``:

* **Gaussian** (BP-HMM, :mod:`models.emissions.gaussian`): ``y_t | z_t = k ~ N(mean_k, cov_k)``
  with a normal-inverse-Wishart prior (:class:`NIW`).
* **VAR(r)** (BP-AR-HMM, :mod:`models.emissions.var`): ``y_t | z_t = k ~ N(coef_k @ x_t, cov_k)``
  with the lagged design ``x_t = [y_{t-1}, ..., y_{t-r}, (1)]`` and a matrix-normal-inverse-
  Wishart prior (:class:`MNIW`). ``ARParams.coef[K, D, P]`` is the one VAR layout.

:mod:`models.emissions.wishart` holds the shared inverse-Wishart pieces and validation. Each
family is split, as in dynamax, into a log-likelihood of every frame under every state
(``[N, T, K]``), masked sufficient statistics given state sequences, conjugate posterior
parameters, and a posterior draw; prior draws are posterior draws with zero statistics.
:class:`GaussianFamily` and :class:`VARFamily` expose these unvalidated jitted cores behind one
protocol (:class:`EmissionFamily`); the module-level functions validate, then call the cores.

Conventions (see CONTRIBUTING.md):

* ``y[N, T, D]``, ``mask[N, T]`` (bool, True = observed), ``z[N, T]`` int. A masked frame
  contributes nothing to likelihoods or statistics; ``y`` may hold NaN there (it is replaced
  by zero with ``jnp.where`` before any arithmetic, so NaN never reaches values or gradients).
* **VAR(r) first frames.** A frame ``t`` is modelled only if ``t >= r`` and frames
  ``t, t-1, ..., t-r`` are all observed (:func:`ar_mask`); the others are conditioned on
  (Fox et al. 2014). Their state is still part of the chain.
* Memory is bounded in ``K``: the ``[N, T, K]`` log-likelihood maps over states with
  ``lax.map`` (one Cholesky solve over ``[N, T, D]`` per state), never materialising
  ``[N, T, K, D, D]``. Cholesky factors and triangular solves replace explicit inverses.
* Everything is pure JAX and jit-able with static shapes; dtypes follow the inputs (float32 by
  default, float64 under ``jax_enable_x64``). Public wrappers validate shapes always and values
  (SPD, ranges, NaN) only when the inputs are concrete, so they also work inside ``jit``.
  Matrix products use ``Precision.HIGHEST`` so accelerators do not drop to TF32.

Default priors (:func:`default_niw`, :func:`default_mniw`) are weakly informative for
standardised data (zero mean, unit variance per dimension): ``dof = D + 2`` (the smallest
integer with a finite mean), ``E[cov] = cov_scale * I``, a broad prior on the mean
(``kappa = 0.1``: prior standard deviation ``sqrt(cov_scale / 0.1) ~ 3.2`` per dimension) and,
for VAR, coefficients centred at zero (``M = 0`` as in Fox et al. 2014) with column precision
``10 I`` (prior standard deviation ``~0.32`` per coefficient given ``cov = I``).
"""

from models.emissions.gaussian import (
    NIW,
    GaussianFamily,
    GaussianParams,
    GaussianStats,
    default_niw,
    gaussian_log_likelihood,
    gaussian_stats,
    niw_log_marginal,
    niw_log_prob,
    niw_posterior,
    sample_niw,
    validate_gaussian_params,
    validate_niw,
)
from models.emissions.protocol import EmissionFamily
from models.emissions.var import (
    MNIW,
    ARParams,
    ARStats,
    VARFamily,
    ar_log_likelihood,
    ar_mask,
    ar_stats,
    default_mniw,
    lagged_design,
    mniw_log_marginal,
    mniw_log_prob,
    mniw_posterior,
    sample_mniw,
    validate_ar_params,
    validate_mniw,
)
from models.emissions.wishart import (
    Array,
    broadcast_prior,
    inv_wishart_draw,
    inv_wishart_log_prob,
    sample_inv_wishart,
)

__all__ = [
    "MNIW",
    "NIW",
    "ARParams",
    "ARStats",
    "Array",
    "EmissionFamily",
    "GaussianFamily",
    "GaussianParams",
    "GaussianStats",
    "VARFamily",
    "ar_log_likelihood",
    "ar_mask",
    "ar_stats",
    "broadcast_prior",
    "default_mniw",
    "default_niw",
    "gaussian_log_likelihood",
    "gaussian_stats",
    "inv_wishart_draw",
    "inv_wishart_log_prob",
    "lagged_design",
    "mniw_log_marginal",
    "mniw_log_prob",
    "mniw_posterior",
    "niw_log_marginal",
    "niw_log_prob",
    "niw_posterior",
    "sample_inv_wishart",
    "sample_mniw",
    "sample_niw",
    "validate_ar_params",
    "validate_gaussian_params",
    "validate_mniw",
    "validate_niw",
]
