"""Parameter sweeps and Monte Carlo runs over the batch simulator (:mod:`hil.batch`).

- :mod:`hil.sweep.spec`: the sweep spec (TOML), the draws, each run's validated scenario;
- :mod:`hil.sweep.run`: running it, the per-law summary, ``runs.csv``;
- :mod:`hil.sweep.plots`: the figures;
- :mod:`hil.sweep.cluster`: local worker processes or a Dask cluster.
"""
