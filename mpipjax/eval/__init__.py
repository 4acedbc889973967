"""Evaluation: controllers in closed loop on simulated walkers, their per-stride results, the
resumable store of those results, and the report (tables and figures).

- :mod:`mpipjax.eval.closed_loop`: the walkers, both engines' closed loop, forecasts.
- :mod:`mpipjax.eval.results`: one controller's stride-level numbers from its run.
- :mod:`mpipjax.eval.store`: those numbers on disk, fingerprinted (resume).
- :mod:`mpipjax.eval.report`: Table 1's Markdown and CSV, Figs. 4-5.
"""
