"""Shared pytest configuration: float64 everywhere (enabled at import, before any test module
builds arrays), the working tree first on sys.path, and one JAX compilation cache per test run.

The cache: tests build the same computations (a solve on the same small mesh, a scene run in
a subprocess) from fresh closures, which JAX's in-memory cache cannot match; the persistent
cache keys on the compiled program itself, so the second compile of an identical program is a
cache read.  The directory is new for every run (a fresh clone measures what a new user
waits) and removed at the end; subprocesses (the CLI, the haptic physics process) inherit it
through the environment.  ``TISSUEJAX_TEST_JAX_CACHE=DIR`` keeps one across runs;
``TISSUEJAX_TEST_JAX_CACHE=off`` disables it.
"""

import atexit
import os
import shutil
import sys
import tempfile

import jax

jax.config.update("jax_enable_x64", True)

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)


def _compilation_cache() -> None:
    choice = os.environ.get("TISSUEJAX_TEST_JAX_CACHE", "")
    if choice == "off":
        return
    if choice:
        path = choice
    else:
        path = tempfile.mkdtemp(prefix="tissuejax-test-jax-cache-")
        atexit.register(shutil.rmtree, path, ignore_errors=True)
    min_secs = "0.2"
    # this process, and every subprocess a test starts (JAX reads these at import);
    # tissuejax fit's own cache setting reads TISSUEJAX_JAX_CACHE (never ~/.cache in tests)
    os.environ.update({"JAX_COMPILATION_CACHE_DIR": path, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": min_secs, "TISSUEJAX_JAX_CACHE": path})
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_secs))


_compilation_cache()
