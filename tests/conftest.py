import os
import shutil
import tempfile

from mpipjax import xla_flags

# One persistent compilation cache for the whole run, shared by the xdist workers and the
# subprocesses the tests start (the CLI, the two-device run): many test files compile the same
# programs (the walker's step on the same world, the filter and MPC at the same shapes), and on
# CI's 2 cores the suite is bound by XLA compiles. The first process to compile a program writes
# it; the others load it. A fresh directory per run (set before JAX starts; workers inherit the
# environment), removed by the process that made it.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
  os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="mpipjax-tests-jax-cache-")
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")

# Before JAX starts its backend: batched MJX programs hang on CPU with XLA's
# concurrency-optimized scheduler (mpipjax.xla_flags).
xla_flags.configure()

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def x64():
  """Run a test with 64-bit floats (dense references are computed in float64)."""
  with jax.enable_x64(True):
    yield


def pytest_unconfigure(config):
  if _OWN_CACHE:
    shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
