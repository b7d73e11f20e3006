"""Process pools whose workers run single-threaded BLAS and torch.

``concurrent.futures`` does not limit BLAS threads; with two OpenBLAS threads
on a 2-core machine small linear algebra ran 10-100x slower, so every worker
pool in precomp is made here.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor

THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def single_threaded() -> None:
    """Limit BLAS/OpenMP/numba (environment) and torch (if already imported or importable cheaply) to one thread."""
    for var in THREAD_VARS:
        os.environ[var] = "1"
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits  # optional

        threadpool_limits(1)
    except ImportError:
        pass


def _init_worker() -> None:
    single_threaded()


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """A process pool of ``workers`` processes, each single-threaded (spawned, so the env applies at import)."""
    import multiprocessing as mp

    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_init_worker)
