"""Limit the BLAS thread pool of this process (an optional speed knob for composition roots).

Recognition multiplies small matrices (~1000 x 128 by 128 x 1000) a few times per frame. With
a multi-threaded OpenBLAS on a busy 2-core computer those products wait on each other's threads:
measured here, one thread made the matching 5x and the VLAD step 7x faster under load, at no
cost when idle. Call :func:`limit_blas_threads` once at start-up (the ``scenefix-db`` CLI and
the benchmarks do); the library never changes process-wide settings on its own.

Uses ``threadpoolctl`` when installed, else the OpenBLAS ``*_set_num_threads*`` entry point of
the libraries already loaded (found in ``/proc/self/maps``). Returns False when neither works.
"""

from __future__ import annotations

import ctypes
import logging
import sys
from pathlib import Path

log = logging.getLogger(__name__)

_SETTERS = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "openblas_set_num_threads",
)


_LIMIT: int | None = None
"""The thread count a composition root asked for (None: never asked)."""


def apply_limit_to_faiss(faiss_module) -> None:
    """Give faiss (its OpenMP pool, imported later than the limit was set, by
    :class:`~shared.scenedb.retrieval.GlobalIndex`) the limit :func:`limit_blas_threads` set, if any.
    Measured at 100 000 photos on a busy 2-core machine: faiss's flat scan took 46 ms a query on
    its default 2 threads, 7-13 ms on one (numpy's scan 23-30 ms)."""
    if _LIMIT is not None:
        faiss_module.omp_set_num_threads(int(_LIMIT))


def limit_blas_threads(n: int = 1) -> bool:
    """Set the BLAS thread count of this process to ``n`` (and faiss's OpenMP threads, now or when
    the retrieval imports it); True when the BLAS limit took effect."""
    global _LIMIT
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    _LIMIT = int(n)
    if "faiss" in sys.modules:
        apply_limit_to_faiss(sys.modules["faiss"])
    try:
        from threadpoolctl import threadpool_limits  # type: ignore[import-not-found]

        threadpool_limits(limits=n, user_api="blas")
        return True
    except ImportError:
        pass
    maps = Path("/proc/self/maps")
    if not maps.is_file():
        return False
    libs = sorted({line.split()[-1] for line in maps.read_text().splitlines()
                   if "openblas" in line.lower() and line.split()[-1].startswith("/")})
    done = False
    for lib in libs:
        try:
            handle = ctypes.CDLL(lib)
        except OSError:
            continue
        for name in _SETTERS:
            fn = getattr(handle, name, None)
            if fn is not None:
                fn.argtypes = [ctypes.c_int]
                fn.restype = None
                fn(int(n))
                done = True
                break
    log.info("BLAS threads limited to %d: %s", n, done)
    return done
