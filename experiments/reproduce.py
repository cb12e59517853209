"""Run every experiment and write figures/<name>.png + figures/<name>.json (`make reproduce`).

    python -m experiments.reproduce                 # default scale (about 18 minutes on 2 cores)
    python -m experiments.reproduce --paper-scale   # the paper's full sizes
    python -m experiments.reproduce --only theorem_bounds --force

An experiment is skipped when its outputs exist and a fingerprint of everything it depends on
(the source of models/, inference/ and experiments/, the scale and the seed) matches the one
recorded when it last ran; `--force` reruns it. Each experiment writes its outputs atomically,
so an interrupted run leaves either the old or the new files, and rerunning picks up where it
stopped. Compiled programs are kept in jax's persistent cache, ``.jax-cache/`` in the
repository unless ``JAX_COMPILATION_CACHE_DIR`` names another folder, so a rerun or a resumed
run does not compile the sampler again (the pipeline experiment: 230 s, then 165 s).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import sys
import time
from pathlib import Path

from experiments.common import FIGURES, ROOT, use_agg_backend, use_compilation_cache, write_json

# In dependency-free order, cheapest first, so a partial run already yields figures.
EXPERIMENTS = (
    "chernoff_73777",
    "theorem_bounds",
    "fig_policy_tree",
    "fig_trajectories",
    "fig_observation",
    "fig_model",
    "pipeline",
    "certificate_coverage",
    "model_comparison",
)

MANIFEST = ".reproduce-manifest.json"


def fingerprint(module_name: str, scale: str, seed: int) -> str:
    digest = hashlib.sha256(f"{module_name}|{scale}|{seed}".encode())
    sources = sorted((ROOT / "models").rglob("*.py")) + sorted((ROOT / "inference").rglob("*.py"))
    # Experiments import one another (fig_model draws pipeline.STAGES): hash them all.
    sources += sorted((ROOT / "experiments").glob("*.py"))
    for path in sources:
        digest.update(path.relative_to(ROOT).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _load_manifest(out_dir: Path) -> dict:
    path = out_dir / MANIFEST
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}  # a corrupt manifest only costs a rerun


def up_to_date(module, out_dir: Path, manifest: dict, stamp: str) -> bool:
    outputs_exist = all(
        (out_dir / f"{name}.json").exists() and (out_dir / f"{name}.png").exists()
        for name in module.OUTPUTS
    )
    return outputs_exist and manifest.get(module.__name__) == stamp


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--paper-scale", action="store_true", help="run at the paper's sizes")
    parser.add_argument("--scale", choices=("tiny", "default", "paper"), default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-dir", type=Path, default=FIGURES)
    parser.add_argument("--force", action="store_true", help="rerun even if up to date")
    parser.add_argument("--only", nargs="+", choices=EXPERIMENTS, help="run only these")
    args = parser.parse_args(argv)
    scale = args.scale or ("paper" if args.paper_scale else "default")
    use_agg_backend()
    use_compilation_cache()

    selected = args.only or EXPERIMENTS
    out_dir = args.out_dir
    manifest = _load_manifest(out_dir)
    timings = {}
    start = time.perf_counter()
    for index, name in enumerate(selected, 1):
        module = importlib.import_module(f"experiments.{name}")
        stamp = fingerprint(name, scale, args.seed)
        label = f"[{index}/{len(selected)}] {name} ({', '.join(module.OUTPUTS)})"
        if not args.force and up_to_date(module, out_dir, manifest, stamp):
            print(f"{label}: up to date, skipped (--force to rerun)", flush=True)
            continue
        print(f"{label}: running at scale {scale!r} ...", flush=True)
        t0 = time.perf_counter()
        module.run(scale=scale, seed=args.seed, out_dir=out_dir)
        timings[name] = time.perf_counter() - t0
        manifest[module.__name__] = stamp
        write_json(out_dir / MANIFEST, manifest)
        print(f"{label}: done in {timings[name]:.1f} s", flush=True)
    total = time.perf_counter() - start
    print(f"reproduce: {len(timings)} experiment(s) run, {total:.1f} s in all; "
          f"outputs in {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
