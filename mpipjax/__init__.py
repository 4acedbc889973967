from __future__ import annotations

# Before anything starts JAX: XLA CPU's concurrency-optimized scheduler off (batched MJX hangs).
from mpipjax import xla_flags as _xla_flags  # noqa: F401
