"""Sweep time against processes (1, 2) and sequences per process, sequence-sharded.

``fit_bphmm(..., shard_sequences=True)`` on generated 3-D Gaussian data (500 frames a
sequence, ``experiments/distributed_fit.py``'s generator, ``BPHMMConfig()``), one chain, in
fresh processes started by ``inference.launch`` (one CPU device each). Each run fits once
(10 sweeps: compilation) and then times a second fit of 20 sweeps in the same processes,
which compiles nothing; the figure is that fit's seconds per sweep. The baseline, measured
in the same run: one process holding all the sequences. Both processes share this machine's
2 cores, so a speed-up of 2 is the most two processes can show here; the figure says what
the partitioned sweep costs in communication and duplicated work, not what more machines
give.

The collectives: the optimised HLO of the two-process sweep (``--xla_dump_to``) is read for
its all-reduce and all-gather operations and the arrays they carry. Measured: XLA's automatic
partitioning of the sweep all-gathers the data themselves (``f32[N,T,D]``), the state
sequences and the masks inside every sweep, so each process holds the whole data set while it
samples, although each passed only its own share; and the gathers go through gloo's TCP
transport. That, not the per-sequence work, sets the two-process sweep time. A sweep that
keeps the data sharded needs the per-sequence moves under an explicit ``shard_map`` with only
the emission statistics and feature counts all-reduced (issue 48's note).

    python -m benchmarks.distributed_scaling [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

from benchmarks import common

ROOT = Path(__file__).resolve().parent.parent
FRAMES = 500

CHILD = textwrap.dedent("""
    import json, sys, time
    import jax
    from experiments.distributed_fit import generated_sequences
    from inference.gibbs import fit_bphmm
    from models.bphmm import BPHMMConfig

    share, frames, sweeps = map(int, sys.argv[1:4])
    P, p = jax.process_count(), jax.process_index()
    y, mask = generated_sequences(p * share, share, frames, seed=0)
    fit = lambda key, n: fit_bphmm(jax.random.PRNGKey(key), y, mask, BPHMMConfig(), 0, n,
                                   shard_sequences=True, progress_bar=False,
                                   compilation_cache=False)
    t = time.perf_counter(); fit(0, 10); first = time.perf_counter() - t
    t = time.perf_counter(); fit(1, sweeps); timed = time.perf_counter() - t
    if p == 0:
        print("RESULT " + json.dumps({"processes": P, "sequences_per_process": share,
                                      "first_fit_s": first, "sweep_s": timed / sweeps}))
""")


def run(processes: int, share: int, sweeps: int, dump: Path | None = None) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-distributed-") as tmp:
        script = Path(tmp) / "child.py"
        script.write_text(CHILD)
        env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        if dump is not None:
            env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_dump_to={dump}"
                                " --xla_dump_hlo_as_text --xla_dump_hlo_module_re=jit__sweeps"
                                " --xla_dump_hlo_pass_re=^$")
        args = [str(script), str(share), str(FRAMES), str(sweeps)]
        command = ([sys.executable, "-W", "ignore", *args] if processes == 1 else
                   [sys.executable, "-m", "inference.launch", "--num-processes",
                    str(processes), *args])
        out = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True,
                             timeout=1800)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    if out.returncode or not lines:
        raise RuntimeError(f"{command} failed:\n{out.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


_COLLECTIVE = re.compile(r"= (\(?[^=]*?\)?) (all-reduce|all-gather|all-to-all|"
                         r"collective-permute)(?:-start)?\(")
_ARRAY = re.compile(r"([a-z]+\d*)\[([\d,]*)\]")
_BYTES = {"f32": 4, "s32": 4, "u32": 4, "f64": 8, "s8": 1, "u8": 1, "pred": 1, "s16": 2}


def collectives(dump: Path) -> dict:
    """The collectives of the optimised sweep module(s) in an XLA dump: per kind, how many
    and the largest array (elements) each moves, and the bytes of all of them together."""
    out: dict = {}
    for path in dump.glob("*after_optimizations.txt"):
        if "_sweeps" not in path.name:
            continue
        for line in path.read_text().splitlines():
            m = _COLLECTIVE.search(line)
            if not m:
                continue
            kind = out.setdefault(m.group(2), {"count": 0, "largest_elements": 0,
                                               "bytes": 0, "shapes": []})
            kind["count"] += 1
            for dtype, dims in _ARRAY.findall(m.group(1)):
                size = 1
                for d in filter(None, dims.split(",")):
                    size *= int(d)
                kind["largest_elements"] = max(kind["largest_elements"], size)
                kind["bytes"] += size * _BYTES.get(dtype, 4)
                if len(kind["shapes"]) < 12:
                    kind["shapes"].append(f"{dtype}[{dims}]")
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one size, 10 sweeps")
    args = parser.parse_args(argv)
    # Two shares at most: a two-process sweep takes seconds (the data gathered every sweep).
    shares, sweeps = ((2,), 10) if args.quick else ((2, 4), 20)
    rows, raw = [], {"frames_per_sequence": FRAMES, "sweeps_timed": sweeps, "runs": []}
    with tempfile.TemporaryDirectory(prefix="bench-distributed-dump-") as dump:
        # The HLO from a run of its own: dumping slows the sweeps it would time (5.8 s a sweep
        # against 2.3 s, measured).
        run(2, shares[0], 1, Path(dump))
        raw["collectives"] = collectives(Path(dump))
    for kind, c in raw["collectives"].items():
        print(f"{kind}: {c['count']} in the sweep, largest {c['largest_elements']} elements, "
              f"{c['bytes'] / 1024:.1f} kB in all; e.g. {', '.join(c['shapes'][:6])}")
    for share in shares:
        two = run(2, share, sweeps)
        one = run(1, 2 * share, sweeps)
        raw["runs"] += [two, one]
        speedup = one["sweep_s"] / two["sweep_s"]
        print(f"{share} sequences per process: 2 processes {two['sweep_s']:.3f} s a sweep, "
              f"1 process holding all {2 * share}: {one['sweep_s']:.3f} s "
              f"(speed-up {speedup:.2f}); first fits {two['first_fit_s']:.0f} s, "
              f"{one['first_fit_s']:.0f} s")
        rows.append(common.row(
            f"sequence-sharded sweep, 2 processes x {share} sequences of {FRAMES} frames "
            f"(`benchmarks/distributed_scaling.py`, 2 cores shared)",
            [common.measure("2 processes", two["sweep_s"], "s")],
            [common.baseline(f"1 process, all {2 * share} sequences", one["sweep_s"], "s",
                             two["sweep_s"])]))
    # Not a `make bench` table row (a measurement behind issue 48's design note): its own file.
    path = common.write_json(Path(__file__).with_suffix(".json"),
                             {"command": common.command("benchmarks.distributed_scaling", argv),
                              "quick": bool(args.quick), "machine": common.machine(),
                              "rows": rows, "raw": raw})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
