"""Sweeps: one controller design tried over a population of rigs, on Dask.

- :mod:`pservo.sweep.spec`: the sweep file (TOML) -> :class:`SweepSpec`;
- :mod:`pservo.sweep.cases`: the cases (grids x random draws, seeds);
- :mod:`pservo.sweep.simulate`: one row = one ``pservo track`` run, in a worker;
- :mod:`pservo.sweep.engine`: the Dask cluster, chunks, streaming to the file;
- :mod:`pservo.sweep.results`: the results dataset (HDF5, ``pservo-sweep/1``).

See docs/sweep.md. Nothing here imports Dask at import time.
"""

from pservo.sweep.spec import SweepSpec, load_spec

__all__ = ["SweepSpec", "load_spec"]
