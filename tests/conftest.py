import atexit
import gc
import os
import shutil
import tempfile

# A persistent compilation cache for this test run: many tests fit the same model at the same
# shapes, and jax recompiles a fresh MCMC object's sweep each time (~25 s each on CI's 2 cores;
# from the cache ~1 s). Set before jax is imported, so xdist's workers and the subprocesses
# that tests start inherit it and share it; the process that makes it (pytest's own, or xdist's
# controller) removes it at exit. Two workers writing one entry at once can leave a partial
# file, which jax reads as an error, warns about and compiles again.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jax-test-cache-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# The suite's programs are compiled far more often than they run long (tiny problems), so the
# tests compile without LLVM's optimisation passes (the default tier took 761 s instead of
# 1030 s on 2 cores) and with XLA:CPU's older loop emitters instead of its MLIR fusion emitters
# (TINY's sweep loop compiled in 13.5 s instead of 17.6-19.5 s, 2026-12-24). Neither
# reassociates floating point (no fast-math), yet the numbers are not bit for bit the default
# compilation's: 12 whole sweeps of TINY, Gaussian and VAR(1) with resampled offsets, draw the
# same features and states at every setting, and their continuous draws differ in float32's
# last bits (at most 4e-5 absolute, in the unnormalised transition weights; 5e-7 elsewhere).
# `make reproduce` and the benchmarks compile at the default settings. A flag already in
# XLA_FLAGS wins.
for flag, value in (("xla_backend_optimization_level", "0"),
                    ("xla_cpu_use_fusion_emitters", "false")):
    if flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{flag}={value}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


@pytest.fixture
def x64():
    """Run one test in float64 (`jax.enable_x64` context) without flipping the global flag."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop every compiled executable after each test module.

    Each XLA:CPU executable holds its own memory mappings, and jax's caches keep them all
    alive, so one process running the whole suite grows past the kernel's limit
    (vm.max_map_count, 65530 by default) and the next compilation segfaults inside LLVM.
    """
    yield
    jax.clear_caches()
    gc.collect()


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Under ``--dist loadgroup`` (``make test``) the tests that share a module-scoped fixture
    (a fitted model) stay together on one worker, as with ``loadfile``; every other test goes
    to whichever worker is free, so no long file of independent tests runs alone at the end."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.items() if info is not None else ()
        if any(name != "_release_compiled_code" and fixtures[-1].scope != "function"
               and fixtures[-1].func.__module__.startswith("tests.") for name, fixtures in defs):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
