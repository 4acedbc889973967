"""mpipjax: Model-Predictive Interaction Primitives in JAX.

Importing the package changes no global setting; see :mod:`mpipjax.xla_flags` for the one XLA
flag the MJX engine needs on CPU.
"""
