"""Helpers shared across pendulab's layers: argument checks, atomic file I/O, figure
setup, CPU devices, vectorizable trigonometry, progress bars, the source import graph,
the executors that run independent units on processes, Dask or SLURM.

Private modules with public names: nothing here is user API, but any pendulab module
may import these names (and these modules import nothing from the rest of pendulab
except :mod:`pendulab.errors`).
"""

__all__: list[str] = []
