"""BP-HMM / BP-AR-HMM Gibbs sweep at the paper's scale (4 x 14000 x 9, L = 20).

Prints, for each emission family:
  * seconds per full sweep (feature updates, re-seeding moves, FFBS, conjugate updates,
    hyperparameters, log joint), compile time excluded, median of several sweeps;
  * sweeps and wall time (compile excluded) until the normalised Hamming distance of the
    current state sequence to the truth drops below 0.05 on generated data with six states.

Baseline: pyhsmm's weak-limit sticky HDP-HMM Gibbs sweep (compiled C++, no feature moves),
measured on the same kind of data and machine (2-core CPU): 0.13 s/sweep (Gaussian) and
0.26-0.38 s/sweep (AR(1)). pyhsmm is not installed here, so these are the issue's reference
numbers; the ratio is ours / theirs (target <= 2). The lower bound on the same hardware, one
scaled forward pass batched over the 4 sequences (``inference.hmm.forward_filter``), is
measured in this run and printed as well.

Usage: python benchmarks/bench_bphmm.py [--frames 14000] [--sweeps 5] [--max-sweeps 200]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from inference import hmm
from inference.gibbs import BPHMMGibbs, normalised_hamming
from models.bphmm import BPHMMConfig

REFERENCE = {"gaussian": (0.13, 0.13), "ar": (0.26, 0.38)}


def six_state_data(emission, num_seq=4, num_frames=14000, dim=9, seg_mean=300, seed=0):
    """Six shared behaviours (each sequence uses 4-6 of them), segments ~ seg_mean frames."""
    rng = np.random.default_rng(seed)
    means = rng.normal(0.0, 1.0, (6, dim)) * 2.0
    coefs = np.array([0.2, -0.3, 0.5, 0.0, -0.5, 0.3])
    usage = [np.arange(6), np.array([0, 1, 2, 3]), np.array([0, 2, 4, 5]), np.array([1, 3, 4, 5])]
    z = np.zeros((num_seq, num_frames), int)
    y = np.zeros((num_seq, num_frames, dim))
    for i in range(num_seq):
        t = 0
        while t < num_frames:
            length = int(rng.integers(seg_mean // 2, 3 * seg_mean // 2))
            z[i, t:t + length] = rng.choice(usage[i])
            t += length
        if emission == "gaussian":
            y[i] = means[z[i]] + 0.5 * rng.standard_normal((num_frames, dim))
        else:
            prev = means[z[i, 0]]
            noise = 0.5 * rng.standard_normal((num_frames, dim))
            for t in range(num_frames):
                a = coefs[z[i, t]]
                prev = a * prev + (1 - a) * means[z[i, t]] + noise[t]
                y[i, t] = prev
    y = (y - y.mean((0, 1))) / y.std((0, 1))
    return jnp.asarray(y, jnp.float32), jnp.ones((num_seq, num_frames), bool), z


def bench(emission, num_frames, num_sweeps, max_sweeps, check_every):
    y, mask, z_true = six_state_data(emission, num_frames=num_frames)
    config = BPHMMConfig(num_features=20, emission=emission, ar_bias=emission == "ar")
    kernel = BPHMMGibbs(config)
    t0 = time.perf_counter()
    init = jax.jit(lambda key, y, m: kernel.init(key, 0, None, (y, m), {}))
    state = jax.block_until_ready(init(jax.random.PRNGKey(0), y, mask))
    t_init = time.perf_counter() - t0
    sweep = jax.jit(lambda s, y, m: kernel.sample(s, (y, m), {}))
    t0 = time.perf_counter()
    sweep = sweep.lower(state, y, mask).compile()
    t_compile = time.perf_counter() - t0

    # Sweeps until Hamming < 0.05 (wall time excludes compile and the Hamming checks).
    wall, reached, ham = 0.0, None, 1.0
    times = []
    for n in range(1, max_sweeps + 1):
        t0 = time.perf_counter()
        state = jax.block_until_ready(sweep(state, y, mask))
        times.append(time.perf_counter() - t0)
        wall += times[-1]
        if n % check_every == 0 or n == max_sweeps:
            ham = normalised_hamming(z_true, np.asarray(state.z["states"]))
            if ham < 0.05 and reached is None:
                reached = (n, wall, int(state.num_active_states))
                if n >= num_sweeps:
                    break
    per_sweep = float(np.median(times[:max(num_sweeps, 1)] if len(times) >= num_sweeps
                                else times))

    # One batched forward pass on the same data (lower bound per pass).
    ll = jnp.zeros((4, num_frames, 20))
    fwd = jax.jit(lambda a, b, c, m: hmm.forward_filter(a, b, c, m)[0])
    args = (jnp.log(jnp.full(20, 1 / 20)), jnp.log(jnp.full((20, 20), 1 / 20)), ll, mask)
    jax.block_until_ready(fwd(*args))
    t0 = time.perf_counter()
    for _ in range(5):
        jax.block_until_ready(fwd(*args))
    t_pass = (time.perf_counter() - t0) / 5

    lo, hi = REFERENCE[emission]
    print(f"[{emission}] N=4 T={num_frames} D=9 L=20 on {jax.devices()[0].platform}")
    print(f"  init {t_init:.1f} s, compile {t_compile:.1f} s")
    print(f"  seconds per sweep (median of {min(len(times), max(num_sweeps, 1))}): "
          f"{per_sweep:.3f} s  (reference pyhsmm {lo}-{hi} s: ratio "
          f"{per_sweep / hi:.2f}-{per_sweep / lo:.2f})")
    print(f"  one batched forward pass (hmm.forward_filter, K=20): {t_pass * 1e3:.1f} ms "
          f"-> sweep = {per_sweep / t_pass:.0f} passes")
    if reached is None:
        print(f"  Hamming < 0.05 not reached in {max_sweeps} sweeps (last {ham:.3f})")
    else:
        print(f"  Hamming < 0.05 after {reached[0]} sweeps, {reached[1]:.1f} s "
              f"({reached[2]} states active)")
    return per_sweep, reached


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=14000)
    parser.add_argument("--sweeps", type=int, default=5, help="sweeps timed at least")
    parser.add_argument("--max-sweeps", type=int, default=200)
    parser.add_argument("--check-every", type=int, default=5)
    parser.add_argument("--emission", choices=["gaussian", "ar", "both"], default="both")
    args = parser.parse_args(argv)
    for emission in (["gaussian", "ar"] if args.emission == "both" else [args.emission]):
        bench(emission, args.frames, args.sweeps, args.max_sweeps, args.check_every)


if __name__ == "__main__":
    main()
