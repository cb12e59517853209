"""The protocol both emission families follow (:class:`GaussianFamily`, :class:`VARFamily`).

A family object holds what the family needs beyond the arrays (the VAR order and bias) and
exposes the jitted cores as methods: they assume valid input (see CONTRIBUTING.md,
"Validation") and are what the sampler calls. Shapes as in CONTRIBUTING.md: ``y[N, T, D]``
(NaN-free: zero masked frames first), ``mask[N, T]`` bool, ``z[N, T]`` int; ``K`` states.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax

Array = jax.Array


class EmissionFamily(Protocol):
    """Per-state emission parameters with a conjugate (normal-)inverse-Wishart prior."""

    params_cls: type[NamedTuple]  # GaussianParams or ARParams, fields with a leading [K]

    def usable(self, mask: Array) -> Array:
        """[N, T] frames that have a likelihood and enter the statistics."""

    def log_likelihood(self, params: Any, y: Array, mask: Array, *,
                       batch_size: int | None = None) -> Array:
        """[N, T, K] log-likelihood of every frame under every state, 0 at unusable frames;
        ``lax.map`` over states, ``batch_size`` of them at once (default one)."""

    def stats(self, y: Array, mask: Array, z: Array, num_states: int) -> Any:
        """Sufficient statistics of the usable frames of each state; ``z`` outside
        ``0 .. num_states - 1`` contributes nothing."""

    def posterior(self, prior: Any, stats: Any) -> Any:
        """Conjugate update of a prior batched over states (zero statistics: the prior)."""

    def sample(self, key: Array, posterior: Any) -> Any:
        """One exact draw of the parameters from a (batched) prior or posterior."""

    def log_prob(self, params: Any, prior: Any) -> Array:
        """Log density of the parameters under a (batched) prior, batch shape."""

    def log_marginal(self, prior: Any, posterior: Any) -> Array:
        """Log marginal likelihood of the frames behind ``posterior`` (parameters integrated
        out), batch shape."""

    def point(self, posterior: Any) -> Any:
        """Plug-in parameters of a posterior (its mean and covariance mode)."""
