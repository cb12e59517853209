"""Is a bad segmentation the sampler's fault or the model's? Compare collapsed posteriors.

On the driver testbed, prints ``log p(F, z | y, hyperparameters)`` with every continuous
variable integrated out (the split-merge move's target, ``inference.split_merge``) for

  * the true segmentation (each sequence's features = the behaviours it shows),
  * the truth with mirror merged into phone, and console merged in too,
  * the last draw of a short run of the sampler,

at fixed hyperparameters (transition concentration 1, stickiness 10, ibp mass 2). When the
sampler's draw scores above the truth, the sampler is doing its job and the model prefers
another segmentation (misspecification, not mixing); when it scores below, it is a mixing
failure.

Usage: python -m benchmarks.bphmm_posterior_check [--emission gaussian|ar] [--hard]
       [--sweeps 60] [--frames 14000] [--ar-order 1] [--coef-prior zero|data]
       [--profile clean|default]
(``--profile``: the testbed profile, ``models.driving.PROFILES``; "clean", the earlier
testbed on which the README's numbers were measured, unless told otherwise. ``--hard``: that
profile with the slow wobble and longer travel, ``wobble_tau_s=0.5, travel_s=0.1``.)
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from inference import collapsed
from inference import sweep as sw
from inference.gibbs import fit_bphmm
from inference.segmentation import normalised_hamming
from models import driving
from models.bphmm import BPHMMConfig
from models.recordings import standardise


def collapsed_log_posterior(fam, data, f, z, gamma=1.0, kappa=10.0, ibp_mass=2.0):
    """(transitions, features, emissions, total) of log p(F, z | y, hyperparameters)."""
    prior = fam.prior(data, f.shape[1])
    parts = collapsed.collapsed_log_posterior(f, z, data, fam, prior, gamma, kappa, ibp_mass)
    return tuple(round(float(v), 1) for v in (*parts, sum(parts)))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--emission", choices=("gaussian", "ar"), default="ar")
    parser.add_argument("--hard", action="store_true")
    parser.add_argument("--sweeps", type=int, default=60)
    parser.add_argument("--frames", type=int, default=14000)
    parser.add_argument("--ar-order", type=int, default=1)
    parser.add_argument("--coef-prior", choices=("zero", "data"), default="zero")
    parser.add_argument("--profile", choices=tuple(driving.PROFILES), default="clean")
    args = parser.parse_args(argv)

    hard = {"wobble_tau_s": 0.5, "travel_s": 0.1} if args.hard else {}
    testbed = driving.TestbedConfig.profile(args.profile, **hard)
    demos = driving.demonstrations(jax.random.PRNGKey(1), testbed, 4, args.frames)
    y, _ = standardise(demos.y, demos.mask)
    y = np.where(demos.mask[..., None], y, 0.0).astype(np.float32)
    config = BPHMMConfig(num_features=20, emission=args.emission,
                         ar_bias=args.emission == "ar", ar_order=args.ar_order,
                         prior_coef_from=args.coef_prior)
    fam = sw.EmissionFamily(config)
    data = sw.make_data(fam, jnp.asarray(y), jnp.asarray(demos.mask))

    z_true = np.asarray(demos.behaviour, np.int32)
    f_true = np.zeros((len(z_true), config.num_features), bool)
    for i in range(len(z_true)):
        f_true[i, np.unique(z_true[i][demos.mask[i]])] = True
    print("(transitions, features, emissions, total)")
    print("truth                       ", collapsed_log_posterior(
        fam, data, jnp.asarray(f_true), jnp.asarray(z_true)))
    z, f = z_true.copy(), f_true.copy()
    for name, b in (("mirror", 5), ("console", 4)):
        z = np.where(z == b, 3, z)
        f[:, 3] |= f[:, b]
        f[:, b] = False
        print(f"truth, {name} merged into phone".ljust(28), collapsed_log_posterior(
            fam, data, jnp.asarray(f), jnp.asarray(z)))

    fit = fit_bphmm(jax.random.PRNGKey(2), y, demos.mask, config, args.sweeps, 1,
                    progress_bar=False)
    z_s = np.asarray(fit.samples["states"][0, -1], np.int32)
    f_s = np.asarray(fit.samples["features"][0, -1]) > 0
    print(f"sampler after {args.sweeps} sweeps".ljust(28), collapsed_log_posterior(
        fam, data, jnp.asarray(f_s), jnp.asarray(z_s)),
        f"states {fit.num_states}, Hamming "
        f"{normalised_hamming(z_true, z_s, demos.mask):.3f}")
    # Travel frames (the pose moving to the next behaviour) carry the entered behaviour's
    # label; a model may well give them states of their own.
    change = np.zeros_like(demos.mask)
    change[:, 1:] = z_true[:, 1:] != z_true[:, :-1]
    travel = np.zeros_like(demos.mask)
    for lag in range(testbed.travel_frames):
        travel[:, lag:] |= change[:, :demos.mask.shape[1] - lag]
    settled = demos.mask & ~travel
    runs = [np.diff(np.flatnonzero(np.diff(np.r_[-1, zs, -1]) != 0)) for zs in z_s]
    print(f"travel frames {travel[demos.mask].mean():.3f} of observed; Hamming on settled "
          f"frames {normalised_hamming(z_true, z_s, settled):.3f}; states with >= 1% of "
          f"frames {int(np.sum(np.bincount(z_s[demos.mask]) >= 0.01 * demos.mask.sum()))}; "
          f"median run {np.median(np.concatenate(runs)):.0f} frames")


if __name__ == "__main__":
    main()
