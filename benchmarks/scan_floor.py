"""The floor under ``inference.hmm``'s forward filter on this CPU (issue 13, item 2: <= 1 ms
per sequence at N = 4, T = 14000, K = 20).

Times a jitted ``lax.scan`` of 14000 steps over a ``[4, 20]`` carry: the forward filter's step
alone (propagate, multiply by the frame's likelihoods, normalise; only the normalisers as
output, no preprocessing), an elementwise step, and a scalar counter. Measured (2-core CPU,
2026-12-23, median of 21; ``hmm.forward_filter`` 3.07 ms and FFBS 3.77 ms per sequence in
``bench_hmm.py`` the same hour)::

    forward step                   4.45 ms per call,  1.11 ms per sequence,  0.32 us per step
    elementwise step [4, 20]       2.15 ms per call,  0.54 ms per sequence,  0.15 us per step
    scalar counter                 0.09 ms per call,  0.02 ms per sequence,  0.01 us per step

So a sequential scan of the bare step is already at 1.1 ms per sequence here, and one of a
single elementwise product over the carry at 0.5: XLA:CPU's cost per loop iteration with a
[4, 20] body, not the arithmetic (400 multiply-adds a step), sets the floor. The filter adds
the filtered probabilities as output ([T, N, K] written step by step) and the likelihoods'
exponentials; taking the logs of the output after the scan instead of inside measured no
faster (10.4 against 13.0 ms per call, minima 9.8 / 9.9).

Usage: PYTHONPATH=. python benchmarks/scan_floor.py
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

N, T, K = 4, 14000, 20


def main():
    rng = np.random.default_rng(0)
    e = jnp.asarray(rng.random((T, N, K)), jnp.float32)
    trans = jnp.asarray(rng.dirichlet(np.ones(K), (N, K)), jnp.float32)

    def forward(e):
        def step(a, e_t):
            a = jnp.sum(a[:, :, None] * trans, axis=1) * e_t
            s = jnp.sum(a, -1)
            return a / s[:, None], s
        return lax.scan(step, e[0], e[1:])[1]

    def elementwise(e):
        return lax.scan(lambda a, e_t: (a * e_t, a[:, 0]), e[0], e[1:])[1]

    def counter(e):
        return lax.scan(lambda c, _: (c + 1.0, c), jnp.zeros((), e.dtype), None,
                        length=T - 1)[1]

    for name, fn in (("forward step", forward), ("elementwise step [4, 20]", elementwise),
                     ("scalar counter", counter)):
        jitted = jax.jit(fn)
        jax.block_until_ready(jitted(e))
        times = []
        for _ in range(21):
            t0 = time.perf_counter()
            jax.block_until_ready(jitted(e))
            times.append(time.perf_counter() - t0)
        ms = 1e3 * np.median(times)
        print(f"{name:28s} {ms:6.2f} ms per call, {ms / N:5.2f} ms per sequence, "
              f"{1e3 * ms / T:5.2f} us per step")


if __name__ == "__main__":
    main()
