"""Export to the device: ``freeze`` (JAX side) and the NumPy-only ``runtime``.

``runtime`` needs only NumPy. Where JAX is not installed (the prosthesis computer) this package
offers the runtime alone, so ``from mpipjax.export.runtime import DeviceController`` works there; the
usual deployment is to copy ``runtime.py`` by itself.
"""

from mpipjax.export.runtime import (
  FORMAT,
  SCHEMA_VERSION,
  ControllerFileError,
  DeviceController,
)

__all__ = ["FORMAT", "SCHEMA_VERSION", "DeviceController", "ControllerFileError"]

try:
  import jax as _jax  # noqa: F401
except ImportError:  # the device: runtime only
  pass
else:
  from mpipjax.export.freeze import FrozenController, channel_ranges, freeze, keys

  __all__ += ["FrozenController", "channel_ranges", "freeze", "keys"]
