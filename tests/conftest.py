from mpipjax import xla_flags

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
