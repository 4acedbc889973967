"""The paper's experiments as ``default_config()`` + ``run(cfg)`` functions of the config tree.

- :mod:`mpipjax.paper.table1`: the simulation experiment (Table 1, Figs. 4-5).
- :mod:`mpipjax.paper.sweep`: sweeps of filter and MPC settings on held-out strides.
"""
