"""What the pseudo-prior of the unused offsets costs a sweep (issue 44).

Times one chain's sweep (`BPHMMGibbs.sample`, jitted, 30 sweeps after 30 of warm-up) on the
driver testbed's 12-frame block averages (4 x 1167 blocks x 9 dims, L = 30, c = 0.05, two
re-splits: the pipeline's sampler), once as committed and once with the pseudo-prior replaced
by the offsets' prior N(0, cov_k / c), which is the sampler before the pseudo-prior: the same
draws of the offsets' law, and a log ratio of 0. Run the two back to back; the machine is
noisy.

    python -m benchmarks.pseudo_prior_cost [--prior]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from inference import sweep as sw
from inference.gibbs import BPHMMGibbs
from models import driving
from models.bphmm import BPHMMConfig
from models.recordings import block_average, standardise


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prior", action="store_true",
                        help="the offsets' prior in place of the pseudo-prior")
    args = parser.parse_args(argv)
    demos = driving.demonstrations(jax.random.PRNGKey(1), driving.TestbedConfig(), 4, 14000)
    y, _ = standardise(demos.y, demos.mask)
    y, mask = block_average(np.where(demos.mask[..., None], y, 0.0), demos.mask, 12)
    y = jnp.asarray(np.where(mask[..., None], y, 0.0), jnp.float32)
    mask = jnp.asarray(mask)
    if args.prior:
        def prior(self, params, data, c):
            shape = (data.y.shape[0], params.cov.shape[0])
            return jnp.zeros(shape + (data.y.shape[-1],)), jnp.full(shape, c)
        sw.EmissionFamily.offset_pseudo_prior = prior
    kernel = BPHMMGibbs(BPHMMConfig(num_features=30, sequence_effects=0.05, num_resplits=2))
    state = kernel.init(jax.random.PRNGKey(0), 0, None, (y, mask), {})
    step = jax.jit(lambda s: kernel.sample(s, (y, mask), {}))
    for _ in range(30):
        state = step(state)
    jax.block_until_ready(state)
    start = time.perf_counter()
    for _ in range(30):
        state = step(state)
    jax.block_until_ready(state)
    print(f"{'prior' if args.prior else 'pseudo-prior'}: "
          f"{(time.perf_counter() - start) / 30:.4f} s a sweep")


if __name__ == "__main__":
    main()
