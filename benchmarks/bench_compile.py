"""Time to the first draw: compilation of a small fit, cold and warm, in fresh processes.

A newcomer's fit: 2000 frames x 3 dimensions of generated Gaussian data (one sequence, two
well-separated halves), ``fit_bphmm(key, y, None, BPHMMConfig(), num_warmup=5,
num_samples=5)``. Each scenario runs in a fresh subprocess with its own persistent cache
folder (``POMDP_HRC_CACHE_DIR``):

- ``cold``: the first fit, an empty cache;
- ``second fit``: in the same process, another key and 100 + 100 sweeps (its own time, and
  that time less the same sweeps' sampling time measured again right after: the compile part);
- ``other shapes``: in the same process, another sequence length and number of sequences
  (2 x 1500; the compiled sweep depends on the data's shape);
- ``warm cache``: a new process whose cache the cold run filled.

For each: seconds, the peak resident memory of the process (``ru_maxrss``) and the number of
backend compilations (jax's monitoring events; cache hits included, so 0 means nothing was
compiled or read). The baseline, in the same run: hmmlearn's ``GaussianHMM(n_components=20)``
fitted by EM to the same data (20 iterations). Targets (issue 45): cold <= 15 s, a second
fit <= 2 s beyond its sampling, a warm new process <= 5 s, peak RSS <= 1 GB.

    python -m benchmarks.bench_compile [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

from benchmarks import common

ROOT = Path(__file__).resolve().parent.parent

CHILD = textwrap.dedent("""
    import json, resource, sys, time
    t_start = time.perf_counter()
    import jax, numpy as np
    from jax import monitoring
    events = []
    monitoring.register_event_duration_secs_listener(lambda n, d, **k: events.append(n))
    from inference.gibbs import fit_bphmm
    from models.bphmm import BPHMMConfig

    def data(N, T):
        rng = np.random.default_rng(0)
        y = rng.normal(size=(N, T, 3)).astype(np.float32)
        y[:, T // 2:] += 3.0
        return y

    def timed(key, y, warmup, samples):
        events.clear()
        t = time.perf_counter()
        fit_bphmm(jax.random.PRNGKey(key), y, None, BPHMMConfig(), warmup, samples,
                  progress_bar=False)
        return (time.perf_counter() - t,
                sum(n.endswith("backend_compile_duration") for n in events))

    def rss_mb():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    out = {}
    scenario = sys.argv[1]
    seconds, compiles = timed(0, data(1, 2000), 5, 5)
    out["first"] = {"seconds": seconds, "since_start": time.perf_counter() - t_start,
                    "compiles": compiles, "rss_mb": rss_mb()}
    if scenario == "cold":
        seconds, compiles = timed(1, data(1, 2000), 100, 100)
        sampling, _ = timed(2, data(1, 2000), 100, 100)
        out["second"] = {"seconds": seconds, "compiles": compiles, "sampling": sampling,
                         "rss_mb": rss_mb()}
        seconds, compiles = timed(3, data(2, 1500), 5, 5)
        out["other_shapes"] = {"seconds": seconds, "compiles": compiles, "rss_mb": rss_mb()}
    print("RESULT " + json.dumps(out))
""")


def child(scenario: str, cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(POMDP_HRC_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", CHILD, scenario], capture_output=True,
                         text=True, env=env, timeout=1800, check=False)
    lines = [line for line in out.stdout.splitlines() if line.startswith("RESULT ")]
    if out.returncode != 0 or not lines:
        raise RuntimeError(f"{scenario} run failed:\n{out.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def hmmlearn_seconds() -> float | None:
    try:
        from hmmlearn.hmm import GaussianHMM
    except ImportError:
        return None
    import numpy as np

    rng = np.random.default_rng(0)
    y = rng.normal(size=(2000, 3))
    y[1000:] += 3.0
    t = time.perf_counter()
    GaussianHMM(n_components=20, n_iter=20, random_state=0).fit(y)
    return time.perf_counter() - t


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_arguments(parser)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-compile-") as tmp:
        cache = Path(tmp) / "cache"
        cold = child("cold", cache)
        warm = child("warm", cache)
    ref = hmmlearn_seconds()
    first, second, shapes = cold["first"], cold["second"], cold["other_shapes"]
    beyond = max(0.0, second["seconds"] - second["sampling"])
    one_fit = max(first["rss_mb"], warm["first"]["rss_mb"])
    peak = max(first["rss_mb"], second["rss_mb"], shapes["rss_mb"], warm["first"]["rss_mb"])
    for name, value in (("cold first fit", first), ("second fit (100 + 100)", second),
                        ("other shapes", shapes), ("warm cache, new process", warm["first"])):
        print(f"{name:26s} {value['seconds']:7.2f} s  {value['compiles']:3d} compilations  "
              f"peak RSS {value['rss_mb']:.0f} MB")
    print(f"second fit beyond its sampling: {beyond:.2f} s; hmmlearn EM fit: {ref} s")

    def base(seconds_ours):
        return ([] if ref is None else
                [common.baseline("hmmlearn GaussianHMM(20) EM fit, 20 iterations", ref, "s",
                                 seconds_ours)])

    rows = [
        common.row("small fit, cold: 1 x 2000 x 3, 5 + 5 sweeps, fresh process, empty cache "
                   "(`benchmarks/bench_compile.py`)",
                   [common.measure(f"{first['compiles']} compilations", first["seconds"], "s")],
                   base(first["seconds"]), target="<= 15 s", met=first["seconds"] <= 15),
        common.row("second fit in the same process, other key, 100 + 100 sweeps: beyond its "
                   "sampling time",
                   [common.measure(f"{second['compiles']} compilations", beyond, "s")],
                   target="<= 2 s", met=beyond <= 2),
        common.row("fit of other shapes in the same process (2 x 1500)",
                   [common.measure(f"{shapes['compiles']} compilations", shapes["seconds"],
                                   "s")]),
        common.row("new process, warm cache: to the first fit's end",
                   [common.measure(f"{warm['first']['compiles']} compilations (cache hits "
                                   "included)", warm["first"]["seconds"], "s")],
                   base(warm["first"]["seconds"]), target="<= 5 s",
                   met=warm["first"]["seconds"] <= 5),
        common.row("peak resident memory of a small fit (the larger of the cold and the warm "
                   "process's first fit); beside it the cold process after its three fits",
                   [common.measure("first fit", one_fit, "MB"),
                    common.measure("after three fits", peak, "MB")],
                   target="<= 1024 MB (a small fit)", met=one_fit <= 1024),
    ]
    common.write_result("bench_compile", rows, quick=args.quick,
                        cmd=common.command("benchmarks.bench_compile", argv),
                        raw={"cold": cold, "warm": warm, "hmmlearn_seconds": ref},
                        out_dir=args.results_dir)


if __name__ == "__main__":
    main()
