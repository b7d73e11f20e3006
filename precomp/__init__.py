"""precomp: reference-trajectory precompensation for precision motion stages.

The package follows the data's path: geometry -> trajectory -> machine -> logs ->
ident -> optimize -> metrics. Heavy dependencies (torch, casadi, trimesh,
matplotlib, numba) are imported inside the functions that need them, so that
``import precomp`` and ``precomp --help`` stay fast.
"""

__version__ = "0.1.0"
