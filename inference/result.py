"""The result of a BP-HMM fit (:class:`BPHMMResult`): draws, per-draw statistics, the point
segmentation, arviz's InferenceData, and the use of the fit (decode, score, save, load) through
the array functions of :mod:`inference.fitted`."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from inference import collapsed, fitted
from inference import sweep as sw
from inference.diagnostics import persistent_diagnostics
from inference.segmentation import normalised_hamming, relabel_first_appearance
from models.bphmm import BPHMMConfig, emission_sites
from models.validation import check_int

__all__ = ["LARGE_STATE_FRACTION", "POINT_FROM", "BPHMMResult", "check_point_from", "load_result"]

# A state is "large" in a draw when it holds at least this fraction of the observed frames.
LARGE_STATE_FRACTION = 0.01


POINT_FROM = ("best_chain", "all")


def check_point_from(point_from):
    """`point_from` if it is one of `POINT_FROM`, else a ValueError naming the choices."""
    if point_from not in POINT_FROM:
        raise ValueError(f"point_from must be one of {POINT_FROM}, got {point_from!r}")


def _chain_log_posterior(result: BPHMMResult, num_draws: int) -> np.ndarray:
    """:meth:`BPHMMResult.chain_log_posterior`: [C, J] at J evenly spaced draws per chain."""
    config = result.config
    fam = sw.EmissionFamily(config)
    data = sw.make_data(fam, jnp.asarray(result.data), jnp.asarray(result.mask))
    samples = result.samples
    num_chains, total = samples["states"].shape[:2]
    draws = np.unique(np.linspace(0, total - 1, min(num_draws, total)).round().astype(int))
    prior = fam.prior(data, config.num_features)

    def hyper(name, c, d):  # the draw's value where the chain resamples it
        if getattr(config, f"resample_{name}") and name in samples:
            return np.asarray(samples[name])[c, d]
        return getattr(config, name)

    def log_hyperprior(name, value):  # Gamma(shape, rate) of a resampled hyperparameter
        if not getattr(config, f"resample_{name}"):
            return 0.0
        shape, rate = getattr(config, f"{name}_prior")
        return jax.scipy.stats.gamma.logpdf(value, shape, scale=1.0 / rate)

    @jax.jit
    def score(f, z, gamma, kappa, mass, conc):
        fam_c = fam if config.sequence_effects is None else fam.with_concentration(conc)
        lp = sum(collapsed.collapsed_log_posterior(f, z, data, fam_c, prior, gamma, kappa, mass))
        lp = lp + sum(log_hyperprior(n, v) for n, v in (
            ("transition_concentration", gamma), ("stickiness", kappa), ("ibp_mass", mass)))
        if config.sequence_effects is not None:
            lp = lp + log_hyperprior("sequence_effects", conc)
        return lp

    dtype = data.y.dtype
    out = np.zeros((num_chains, len(draws)))
    for c in range(num_chains):
        for j, d in enumerate(draws):
            conc = (hyper("sequence_effects", c, d) if config.sequence_effects is not None
                    else 0.0)
            out[c, j] = float(score(
                jnp.asarray(samples["features"][c, d]).astype(bool),
                jnp.asarray(samples["states"][c, d]).astype(jnp.int32),
                *(jnp.asarray(v, dtype) for v in (
                    hyper("transition_concentration", c, d), hyper("stickiness", c, d),
                    hyper("ibp_mass", c, d), conc))))
    return out


@dataclass
class BPHMMResult:
    """Output of :func:`fit_bphmm`.

    Attributes:
      mcmc: the numpyro MCMC object that ran the fit's chunks of sweeps (its own samples are
        the last chunk's; ``samples`` and ``stats`` hold the fit). It is shared with later
        fits of the same config, data shape and chain layout, which run on it: read the fit
        from this result, not from ``mcmc`` after another fit.
      samples: dict site -> numpy [chains, draws, ...] (states as int8/int16).
      stats: dict of per-draw numpy arrays [C, S, ...]: "log_joint", "obs_log_lik"
        (log p(y | z, theta)), "num_active_states", "num_shared_features", "log_likelihood"
        [C, S, N] (forward-algorithm log p(y_i | f_i, eta_i, theta)) and the move counts of
        each sweep (:class:`inference.sweep.SweepInfo` fields).
      config, mask: the inputs; data: the training y [N, T, D] (masked frames zeroed), used
        by :meth:`pointwise_log_likelihood` and :meth:`chain_log_posterior`.
      point_from: the draws :attr:`segmentation` is chosen among: "best_chain" (default; the
        draws of the chain with the highest mean :meth:`chain_log_posterior`) or "all" (every
        chain's draws; also used without ``data``). Fixed at construction: the point and
        everything read from it (:attr:`hamming_to_point`, :attr:`idata`) are cached.

    Using the fit (:mod:`inference.fitted`): :meth:`decode` and :meth:`log_predictive` for new
    recordings, :meth:`pointwise_log_likelihood` (in :attr:`idata`, for ``az.loo`` /
    ``az.compare``), :meth:`save` and :meth:`load`.
    """

    mcmc: Any
    samples: dict
    stats: dict
    config: BPHMMConfig
    mask: np.ndarray
    max_candidates: int = 50
    data: np.ndarray | None = None
    point_from: str = "best_chain"
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        check_point_from(self.point_from)

    @cached_property
    def idata(self):
        """arviz InferenceData.

        posterior: every site except the state sequences (in ``samples["states"]``); with
        sequence offsets, ``emission_offsets`` of the pairs whose feature is off are the
        sampler's pseudo-prior draws (docs/usage.md, step 1), not posterior draws.
        sample_stats, label-invariant, so R-hat across chains means something: ``lp`` (log
        joint), ``obs_log_lik`` (log p(y | z, theta), which the eta terms of lp do not drown),
        ``num_active_states``, ``num_shared_features`` (used by >= 2 sequences),
        ``num_large_states`` (states with >= 1% of the observed frames, so without the
        transient ones),
        ``hamming_to_point`` (each draw's distance to :attr:`segmentation`), and per move the
        acceptance rate of the sweep (``<move>_accept_rate``, NaN when the move was not tried)
        and its tries.
        log_likelihood: ``y`` [chain, draw, sequence, block], the pointwise log-likelihood of
        blocks of 100 frames (:meth:`pointwise_log_likelihood`), which ``az.loo`` and
        ``az.compare`` take; without the training data (a result built by hand), the
        forward-algorithm marginal of each sequence [chain, draw, sequence].
        """
        import arviz as az

        posterior = {k: v for k, v in self.samples.items() if k != "states"}
        dims = {"features": ["sequence", "feature"], "feature_weights": ["feature"],
                "transition_weights": ["sequence", "from_feature", "to_feature"],
                "emission_cov": ["feature", "dim", "dim_"], "emission_mean": ["feature", "dim"],
                "ar_coef": ["feature", "dim", "lag_dim"], "y": ["sequence"],
                "emission_offsets": ["sequence", "feature", "dim"],
                "hyper_accept_rate": ["hyperparameter"]}
        st = self.stats
        sample_stats = {"lp": st["log_joint"], "obs_log_lik": st["obs_log_lik"],
                        "num_active_states": st["num_active_states"],
                        "num_shared_features": st["num_shared_features"],
                        "num_large_states": self.num_large_states,
                        "hamming_to_point": self.hamming_to_point,
                        "feature_flips": st["feature_flips"],
                        "hyper_accept_rate": st["hyper_accept_rate"]}
        for move in ("birth", "death", "split", "merge", "resplit", "swap"):
            if f"{move}_tries" not in st:  # a fit saved before the move existed
                continue
            tries, accepts = st[f"{move}_tries"], st[f"{move}_accepts"]
            with np.errstate(invalid="ignore", divide="ignore"):
                sample_stats[f"{move}_accept_rate"] = np.where(tries > 0, accepts / tries, np.nan)
            sample_stats[f"{move}_tries"] = tries
        if self.data is not None:
            log_lik = self.pointwise_log_likelihood()
            dims["y"] = ["sequence", "block"]
        else:
            log_lik = st["log_likelihood"]
        return az.from_dict(
            posterior=posterior, sample_stats=sample_stats,
            log_likelihood={"y": log_lik},
            coords={"hyperparameter": ["stickiness", "transition_concentration",
                                       "sequence_effects"][:st["hyper_accept_rate"].shape[-1]]},
            dims={k: v for k, v in dims.items()
                  if k in posterior or k in ("y", "hyper_accept_rate")})

    def pointwise_log_likelihood(self, *, block_frames: int = 100, skip_frames: int = 0,
                                 score_mask=None) -> np.ndarray:
        """[C, M, N, B] log p(block | earlier frames of its sequence, draw): the "points" of
        ``az.loo`` (:func:`inference.fitted.pointwise_log_likelihood` says why blocks)."""
        if self.data is None:
            raise ValueError("pointwise_log_likelihood needs the training data "
                             "(BPHMMResult.data is None)")
        score = partial(fitted.pointwise_log_likelihood, self.samples, self.config, self.data,
                        self.mask, block_frames=block_frames, skip_frames=skip_frames)
        if score_mask is not None:
            return score(score_mask=score_mask)
        key = ("pointwise", block_frames, skip_frames)
        if key not in self._cache:
            self._cache[key] = score()
        return self._cache[key]

    def decode(self, y, mask=None, *, max_draws: int = 100) -> fitted.Decoding:
        """States of new recordings in this fit's labels (:func:`inference.fitted.decode`).

        y: [N, T, D] new sequences; mask: [N, T] bool or None. Returns a
        :class:`inference.fitted.Decoding` (Viterbi states, label marginals averaged over
        draws, log predictive per sequence).
        """
        self._check_new_data(y, mask)  # before the draws are built
        return fitted.decode(self._predictive_draws(max_draws), self.config, y, mask)

    def log_predictive(self, y, mask=None, *, skip_frames: int = 0, score_mask=None,
                       block_frames: int = 100, max_draws: int = 100) -> fitted.LogPredictive:
        """Held-out log p(y_i | training data) per sequence, per frame and per block, with
        Monte Carlo standard errors (:func:`inference.fitted.log_predictive`)."""
        self._check_new_data(y, mask)
        return fitted.log_predictive(self._predictive_draws(max_draws), self.config, y, mask,
                                     skip_frames=skip_frames, score_mask=score_mask,
                                     block_frames=block_frames)

    def _check_new_data(self, y, mask):
        dim = self.samples[emission_sites(self.config)[1]].shape[-1]
        fitted.check_new_data(self.config, dim, y, mask)

    def _predictive_draws(self, max_draws):
        key = ("predictive", max_draws)
        if key not in self._cache:
            self._cache[key] = fitted.predictive_draws(self.samples, self.config, self.mask,
                                                       self._point(), max_draws=max_draws)
        return self._cache[key]

    def save(self, path) -> None:
        """Write the fit to one netCDF file, atomically (:func:`inference.fitted.save_fit`):
        ``idata`` through arviz, plus what :meth:`decode` and :meth:`load` need, versioned."""
        fitted.save_fit(path, self.idata, states=self.samples["states"], stats=self.stats,
                        mask=self.mask, data=self.data, config=self.config,
                        max_candidates=self.max_candidates, point_from=self.point_from)

    @staticmethod
    def load(path) -> BPHMMResult:
        """Read a fit written by :meth:`save` (a clear error for another format version)."""
        return load_result(path)

    @cached_property
    def hamming_to_point(self) -> np.ndarray:
        """[C, S] normalised Hamming distance of every draw's states to :attr:`segmentation`."""
        z = self.samples["states"]
        point = self.segmentation
        return np.array([[normalised_hamming(point, z[c, d], self.mask)
                          for d in range(z.shape[1])] for c in range(z.shape[0])])

    def num_states_above(self, fraction: float) -> np.ndarray:
        """[C, S] number of states holding at least ``fraction`` of the observed frames in each
        draw (label-invariant). Unlike ``num_active_states`` it ignores the short transient
        states that come and go between behaviours, so its R-hat says whether chains agree on
        the behaviours themselves."""
        if not 0 < fraction <= 1:
            raise ValueError(f"fraction must be in (0, 1], got {fraction}")
        z = self.samples["states"][:, :, self.mask]  # [C, S, observed frames]
        need = fraction * z.shape[-1]
        return np.array([[int(np.sum(np.bincount(z[c, d].astype(np.int64)) >= need))
                          for d in range(z.shape[1])] for c in range(z.shape[0])])

    @cached_property
    def num_large_states(self) -> np.ndarray:
        """[C, S] states with at least 1% of the observed frames in each draw
        (:meth:`num_states_above`), the count the BP-HMM benchmarks compare with the truth."""
        return self.num_states_above(LARGE_STATE_FRACTION)

    @property
    def truncation_saturated(self) -> bool:
        """Whether the states holding at least 1% of the observed frames number
        ``num_features - 1`` or more in most draws: the truncation then cuts the beta process
        where the data want more states (``fit_bphmm`` warns; raise ``num_features``)."""
        return bool(np.mean(self.num_large_states >= self.config.num_features - 1) > 0.5)

    def persistent_diagnostics(self, min_mean_run: float, **kwargs):
        """Convergence of the persistent states over every chain's draws
        (:func:`inference.diagnostics.persistent_diagnostics`; `min_mean_run` in fitted
        frames, i.e. blocks when the fit is of block averages)."""
        return persistent_diagnostics(self.samples["states"], self.mask,
                                      min_mean_run=min_mean_run, **kwargs)

    def chain_log_posterior(self, num_draws: int = 10) -> np.ndarray:
        """[C, J] ``log p(y, F, z, h)`` at J = min(num_draws, draws) evenly spaced draws of
        each chain, the last included: :func:`inference.collapsed.collapsed_log_posterior` (every
        continuous variable integrated out) at the draw's hyperparameters h, plus the log
        prior density of those the config resamples. One function of the draw for every
        chain (the log posterior of (F, z, h) up to ``log p(y)``), so chains compare: a chain
        that stays in a worse mode scores lower. Needs the training data (``data``)."""
        num_draws = check_int("num_draws", num_draws, 1)
        if self.data is None:
            raise ValueError("chain_log_posterior needs the training data (BPHMMResult.data "
                             "is None)")
        key = ("chain_log_posterior", num_draws)
        if key not in self._cache:
            self._cache[key] = _chain_log_posterior(self, num_draws)
        return self._cache[key]

    @cached_property
    def diagnostics(self) -> dict:
        """R-hat and bulk ESS of the label-invariant statistics (arviz), and the overall
        acceptance rate of each move: {"rhat": {...}, "ess_bulk": {...},
        "acceptance": {...}}. R-hat is NaN for a statistic constant within every chain."""
        import warnings

        import arviz as az

        names = ("num_active_states", "num_large_states", "obs_log_lik", "hamming_to_point",
                 "num_shared_features", "lp")
        view = az.InferenceData(posterior=self.idata.sample_stats[list(names)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            rhat, ess = az.rhat(view), az.ess(view, method="bulk")
        acceptance = {}
        for move in ("birth", "death", "split", "merge", "resplit", "swap"):
            if f"{move}_tries" not in self.stats:  # a fit saved before the move existed
                continue
            tries = int(self.stats[f"{move}_tries"].sum())
            acceptance[move] = (float(self.stats[f"{move}_accepts"].sum() / tries) if tries
                                else float("nan"))
        return {"rhat": {n: float(rhat[n]) for n in names},
                "ess_bulk": {n: float(ess[n]) for n in names}, "acceptance": acceptance}

    @property
    def num_draws(self) -> int:
        """Draws kept, over all chains."""
        return int(self.stats["log_joint"].size)

    def _point(self):
        """Index (flat over chains x draws) of the point estimate; see :attr:`segmentation`."""
        if "point" not in self._cache:
            num_chains, num_draws = self.samples["states"].shape[:2]
            z = self.samples["states"].reshape((-1,) + self.samples["states"].shape[2:])
            first, count = 0, len(z)
            if self.point_from == "best_chain" and num_chains > 1 and self.data is not None:
                best = int(np.argmax(self.chain_log_posterior().mean(1)))
                first, count = best * num_draws, num_draws
            cand = first + np.unique(np.linspace(0, count - 1, min(self.max_candidates, count))
                                     .round().astype(int))
            dist = np.zeros((len(cand), len(cand)))
            for a in range(len(cand)):
                for b in range(a + 1, len(cand)):
                    dist[a, b] = dist[b, a] = normalised_hamming(z[cand[a]], z[cand[b]],
                                                                 self.mask)
            self._cache["point"] = int(cand[np.argmin(dist.mean(1))])
        return self._cache["point"]

    @property
    def segmentation(self) -> np.ndarray:
        """Point estimate z [N, T] int32, states relabelled 0..K-1 by first appearance.

        It is the draw that minimises the mean Hungarian-matched Hamming distance to the
        other draws, among at most ``max_candidates`` evenly spaced draws of the chain with
        the highest mean :meth:`chain_log_posterior` (``point_from="best_chain"``, the
        default), or of all chains (``point_from="all"``, or without the training data).
        Over chains that have mixed the two agree; when one chain stays in a worse mode (its
        R-hat shows it), a medoid over all chains can be a draw of that mode.
        """
        z = self.samples["states"].reshape((-1,) + self.samples["states"].shape[2:])
        return relabel_first_appearance(z[self._point()], self.mask)[0]

    @property
    def point_chain(self) -> int:
        """The chain whose draw is :attr:`segmentation`."""
        return self._point() // self.samples["states"].shape[1]

    @property
    def num_states(self) -> int:
        """Number of states used by :attr:`segmentation` at observed frames."""
        return int(np.unique(self.segmentation[self.mask]).size)

    @property
    def num_states_posterior(self) -> dict:
        """Posterior over the number of states used by z: {K: probability} over all draws."""
        values, counts = np.unique(self.stats["num_active_states"], return_counts=True)
        return {int(v): float(c / counts.sum()) for v, c in zip(values, counts)}

    def emission_params(self):
        """Emission parameters of the point segmentation's states, in its relabelled order."""
        d = self._point()
        z = self.samples["states"].reshape((-1,) + self.samples["states"].shape[2:])[d]
        order = relabel_first_appearance(z, self.mask)[1]
        names = emission_sites(self.config)
        flat = [self.samples[n].reshape((-1,) + self.samples[n].shape[2:])[d][order]
                for n in names]
        cls = self.config.emission_family().params_cls
        return cls(*flat)


def load_result(path) -> BPHMMResult:
    """Read a fit written by :meth:`BPHMMResult.save` (a clear error for another format
    version); it has no MCMC object (``mcmc`` is None)."""
    return BPHMMResult(None, **fitted.read_fit(path))
