"""Why the testbed's chains disagree (issue 10: R-hat above 1.1 on the pipeline's fit).

Runs the pipeline's BP-HMM fit of the driver testbed (``inference.pipeline.fit_states`` at
the given scale and seed: four chains, default profile, Gaussian emissions on 12-frame
blocks with sequence offsets) and, at each chain's last draw:

1. the collapsed log posterior ``log p(y, F, z | hyperparameters)``
   (:func:`inference.collapsed.collapsed_log_posterior`, every chain at the best chain's
   hyperparameters, so that the numbers compare) and the states each chain uses per sequence
   with the true behaviour each one mostly covers;
2. the best single swap of the swap move (two features exchange their labels in one
   sequence, :func:`inference.split_merge.swap_once`): its change in the collapsed target;
3. the chain relabelled onto the best chain's correspondence: each (sequence, state) of the
   chain takes the label of the best chain's state that holds most of its frames (z itself
   unchanged), and the collapsed log posterior of the result.

The measurements made with it, and what they showed, are in docs/measurements/chain_modes.md.

Usage: PYTHONPATH=. python benchmarks/chain_modes.py [--seed 0] [--scale default]
[--num-warmup N] [--num-samples N] [--set FIELD=VALUE ...] [--testbed FIELD=VALUE ...]
[--oracle-shift] [--single-block PASSES]
(--set: any BPHMMConfig field of the fit; --testbed: any TestbedConfig field of the data)
"""

from __future__ import annotations

import argparse
import ast

import jax
import jax.numpy as jnp
import numpy as np

from inference import split_merge as sm
from inference import sweep as sw
from inference.segmentation import normalised_hamming


def relabel_onto(z, f, z_ref, mask):
    """z and f with each (sequence, state) relabelled to the reference state that holds most
    of its frames (states of one sequence that map to one reference state are merged)."""
    z_new, f_new = np.array(z), np.zeros_like(f)
    for i in range(z.shape[0]):
        for k in np.unique(z[i][mask[i]]):
            here = (z[i] == k) & mask[i]
            target = np.bincount(z_ref[i][here]).argmax()
            z_new[i][z[i] == k] = target
            f_new[i, target] = True
    return z_new, f_new


def errors_near_switches(truth, seg, mask, radius=1):
    """(Hamming, its part from blocks within `radius` blocks of a change of the true behaviour,
    the share of blocks that lie there), after the one-to-one matching of normalised_hamming."""
    from scipy.optimize import linear_sum_assignment

    truth, seg, mask = np.asarray(truth), np.asarray(seg), np.asarray(mask, bool)
    near = np.zeros_like(mask)
    change = np.zeros_like(mask)
    change[:, 1:] = (truth[:, 1:] != truth[:, :-1]) & mask[:, 1:] & mask[:, :-1]
    for shift in range(-radius, radius + 1):  # a change at t: blocks t - 1 - radius .. t + radius
        near |= np.roll(change, shift, axis=1) | np.roll(change, shift - 1, axis=1)
    near &= mask
    conf = np.zeros((truth.max() + 1, seg.max() + 1))
    np.add.at(conf, (truth[mask], seg[mask]), 1)
    rows, cols = linear_sum_assignment(-conf)
    partner = dict(zip(cols, rows))
    wrong = mask & (np.vectorize(lambda k: partner.get(k, -1))(seg) != truth)
    total = mask.sum()
    return wrong.sum() / total, (wrong & near).sum() / total, near.sum() / total


def single_block_probe(f, z, mask, score, hyper, passes, rng, small=0.05, reach=2):
    """Is a chain's draw stable under single-block moves with every continuous variable
    integrated out? ``passes`` passes over the blocks of the states holding less than
    ``small`` of the blocks and the ``reach`` blocks either side of each: each block in turn
    takes a state drawn from its conditional under the collapsed posterior ``score`` (exact,
    one evaluation per candidate) among every state in use, its sequence's feature switched
    on, and the feature it left switched off if no block of that sequence uses it any more.
    A probe of the draw's neighbourhood (the blocks visited depend on z), not a kernel.
    Returns (f, z) after the passes."""
    f, z = np.array(f, bool), np.array(z, np.int32)

    @jax.jit
    def candidates_score(f, z, i, t, cands):
        def one(k):
            z_k = z.at[i, t].set(k)
            f_k = f.at[i, k].set(True)
            return score(f_k.at[i, z[i, t]].set(jnp.any(z_k[i] == z[i, t])), z_k, *hyper)
        return jax.vmap(one)(cands)

    for _ in range(passes):
        sizes = np.bincount(z[mask], minlength=f.shape[1])
        near = (sizes[z] < small * mask.sum()) & mask
        sites = near.copy()
        for shift in range(1, reach + 1):  # the blocks either side, within the sequence
            sites[:, shift:] |= near[:, :-shift]
            sites[:, :-shift] |= near[:, shift:]
        for i, t in zip(*np.nonzero(sites & mask)):
            cands = np.flatnonzero(np.bincount(z[mask], minlength=f.shape[1]) > 0)
            logp = np.asarray(candidates_score(jnp.asarray(f), jnp.asarray(z), i, t,
                                               jnp.asarray(cands, jnp.int32)))
            p = np.exp(logp - logp.max())
            k, old = cands[rng.choice(len(cands), p=p / p.sum())], z[i, t]
            z[i, t] = k
            f[i, k], f[i, old] = True, np.any(z[i] == old)
    return f, z


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scale", default="default")
    parser.add_argument("--num-warmup", type=int, default=None)
    parser.add_argument("--num-samples", type=int, default=None)
    parser.add_argument("--single-block", type=int, default=0, metavar="PASSES",
                        help="probe each chain's last draw with PASSES passes of single-block "
                             "reassignments from the collapsed conditional (see the docstring)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a BPHMMConfig field of the fit (Python literal), repeatable")
    parser.add_argument("--testbed", action="append", default=[], metavar="FIELD=VALUE",
                        help="a TestbedConfig field of the data (Python literal), repeatable")
    parser.add_argument("--oracle-shift", action="store_true",
                        help="subtract each driver's posture (from the truth) before the fit")
    args = parser.parse_args(argv)

    from inference import pipeline
    from models import driving
    from models.recordings import standardise

    s = pipeline.scale_settings(args.scale)
    if args.num_warmup is not None:
        s["num_warmup"] = args.num_warmup
    if args.num_samples is not None:
        s["num_samples"] = args.num_samples
    def fields(items, flag):
        out = {}
        for item in items:
            field, sep, value = item.partition("=")
            if not sep:
                parser.error(f"{flag} expects FIELD=VALUE, got {item!r}")
            out[field] = ast.literal_eval(value)
        return out

    s["sampler"] = fields(args.set, "--set")
    config = driving.TestbedConfig(**fields(args.testbed, "--testbed"))
    k_demo, k_fit = jax.random.split(jax.random.PRNGKey(args.seed), 8)[:2]
    demos = driving.demonstrations(k_demo, config, s["num_sequences"], s["num_frames"])
    y, _ = standardise(demos.y, demos.mask)
    y = np.where(demos.mask[..., None], y, 0.0)
    if args.oracle_shift:  # each driver's mean straight-ahead frame moved to the drivers' mean
        straight = (np.asarray(demos.behaviour) == driving.STRAIGHT) & demos.mask
        posture = np.stack([y[i][straight[i]].mean(0) for i in range(y.shape[0])])
        y = np.where(demos.mask[..., None], y - (posture - posture.mean(0))[:, None], 0.0)
    # c as the pipeline chooses it, from the data, unless --set gives it.
    if "sequence_effects" in s["sampler"]:
        s["sequence_effects"] = s["sampler"]["sequence_effects"]
    s, _ = pipeline.select_sequence_effects(jax.random.fold_in(k_fit, 1), y, demos.mask, s)
    fit, bp_config, *_ = pipeline.fit_states(k_fit, y, demos.mask, s, config.epoch_frames)
    block = s["block_frames"]
    mask = np.asarray(fit.mask)
    truth = np.asarray(demos.behaviour)[:, ::block][:, :mask.shape[1]]
    print("diagnostics:", fit.diagnostics["rhat"])
    print(f"Hamming of the point segmentation (blocks): "
          f"{normalised_hamming(truth, np.asarray(fit.segmentation), mask):.3f}")
    ham, ham_near, share_near = errors_near_switches(truth, np.asarray(fit.segmentation), mask)
    print(f"  of which {ham_near:.3f} from the blocks within one block of a true switch "
          f"({share_near:.3f} of all blocks), {ham - ham_near:.3f} from the rest")
    print("chains' mean collapsed log posterior (last 10 draws):",
          np.round(fit.chain_log_posterior().mean(1), 1))
    draws = np.asarray(fit.samples["states"])  # [chains, draws, N, T]
    used = np.array([[len(np.unique(d[mask])) for d in chain] for chain in draws])
    print("states used, each chain's mean over each 300 draws:",
          [[round(float(part.mean()), 2) for part in np.array_split(row, max(1, row.size // 300))]
           for row in used])

    fam = sw.EmissionFamily(bp_config)
    data = sw.make_data(fam, jnp.asarray(fit.data), jnp.asarray(mask))
    prior = fam.prior(data, bp_config.num_features)
    prior2 = jax.tree.map(lambda a: a[:2], prior)
    last = {k: np.asarray(v[:, -1]) for k, v in fit.samples.items()}
    num_chains = last["states"].shape[0]

    def hypers(c):
        return tuple(float(last[n][c]) if n in last else float(getattr(bp_config, n))
                     for n in ("transition_concentration", "stickiness", "ibp_mass"))

    @jax.jit
    def score(f, z, g, k, m):
        return sum(sw.collapsed_log_posterior(f, z, data, fam, prior, g, k, m))

    @jax.jit
    def swap_gain(f, z, i, ka, kb, g, k, m):
        zi = z[i]
        z_new = z.at[i].set(jnp.where(zi == ka, kb, jnp.where(zi == kb, ka, zi)))
        f_new = f.at[i, ka].set(f[i, kb]).at[i, kb].set(f[i, ka])

        def target(fc, zc):
            return sm.collapsed_pair_log_target(fc, zc, ka, kb, data, prior2, fam, g, k, m)

        return target(f_new, z_new) - target(f, z)

    def as_jax(f, z):
        return jnp.asarray(f).astype(bool), jnp.asarray(z).astype(jnp.int32)

    lp0 = [float(score(*as_jax(last["features"][c], last["states"][c]), *hypers(c)))
           for c in range(num_chains)]
    best = int(np.argmax(lp0))
    h = hypers(best)
    lp = [float(score(*as_jax(last["features"][c], last["states"][c]), *h))
          for c in range(num_chains)]
    for c in range(num_chains):
        f, z = last["features"][c].astype(bool), last["states"][c]
        print(f"chain {c}: log posterior {lp[c]:.1f} ({lp[c] - lp[best]:+.1f} against chain "
              f"{best}); states per sequence with the behaviour each mostly covers:")
        for k in np.unique(z[mask]):
            per = [int(np.sum((z[i] == k) & mask[i])) for i in range(z.shape[0])]
            top = [driving.BEHAVIOURS[np.bincount(truth[i][(z[i] == k) & mask[i]]).argmax()]
                   if per[i] else "-" for i in range(z.shape[0])]
            print(f"  {k:2d}: {per} {top}")
        used = np.flatnonzero(f.any(0))
        others = [(i, a, b) for i in range(f.shape[0]) for a in used for b in used
                  if a < b and (f[i, a] or f[i, b])]
        gains = [float(swap_gain(*as_jax(f, z), i, a, b, *h)) for i, a, b in others]
        j = int(np.argmax(gains))
        print(f"  best single swap: sequence {others[j][0]}, features {others[j][1]} <-> "
              f"{others[j][2]}: {gains[j]:+.1f} nats")
        if c != best:
            z_r, f_r = relabel_onto(z, f, last["states"][best], mask)
            lp_r = float(score(*as_jax(f_r, z_r), *h))
            print(f"  relabelled onto chain {best}'s states at fixed z: {lp_r:.1f} "
                  f"({lp_r - lp[c]:+.1f} against this chain, {lp_r - lp[best]:+.1f} against "
                  f"chain {best})")
        if args.single_block:
            f_p, z_p = single_block_probe(f, z, mask, score, h, args.single_block,
                                          np.random.default_rng(args.seed))
            lp_p = float(score(*as_jax(f_p, z_p), *h))
            sizes = np.bincount(z_p[mask])
            print(f"  after {args.single_block} passes of single-block reassignments: "
                  f"{lp_p:.1f} ({lp_p - lp[c]:+.1f}), {int(np.sum(sizes > 0))} states used")


if __name__ == "__main__":
    main()
