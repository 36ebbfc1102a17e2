"""Limit the threads of the OpenBLAS copies bundled with numpy and scipy, at run time.

The reduced camera systems of the incremental solver are small (a few hundred unknowns): with
several BLAS threads on a 2-core machine shared with other work, OpenBLAS spends more time
spinning than computing (measured here: 600x600 Cholesky 4.8 ms on 1 thread, 440 ms on 2 threads
under load). The solver therefore runs its dense algebra single-threaded. There is no
threadpoolctl in the environment, so the bundled libraries' own ``*_set_num_threads`` entry points
are called through ctypes; if they cannot be found nothing happens (only speed is affected).
"""
from __future__ import annotations

import contextlib
import ctypes
import glob
import os
from typing import Iterator

_LIBS: list[tuple[ctypes.CDLL, str, str]] | None = None


def _find() -> list[tuple[ctypes.CDLL, str, str]]:
    global _LIBS
    if _LIBS is not None:
        return _LIBS
    _LIBS = []
    import numpy
    import scipy

    names = [("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
             ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
             ("openblas_set_num_threads", "openblas_get_num_threads")]
    seen = set()
    for pkg in (numpy, scipy):
        base = os.path.dirname(os.path.dirname(pkg.__file__))
        libdir = os.path.join(base, f"{pkg.__name__}.libs")
        for path in sorted(glob.glob(os.path.join(libdir, "*openblas*.so*"))):
            if path in seen:
                continue
            seen.add(path)
            try:
                lib = ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
            except OSError:
                continue
            for set_name, get_name in names:
                if hasattr(lib, set_name) and hasattr(lib, get_name):
                    getattr(lib, get_name).restype = ctypes.c_int
                    _LIBS.append((lib, set_name, get_name))
                    break
    return _LIBS


@contextlib.contextmanager
def blas_threads(n: int | None, scipy_only: bool = False) -> Iterator[None]:
    """Run the block with at most `n` BLAS threads (None: leave unchanged). `scipy_only`: set
    only scipy's bundled OpenBLAS (`scipy.linalg`: triangular solves, LAPACK), numpy's keeps
    its setting. numpy and scipy each bundle their own OpenBLAS with its own thread pool: with
    both at 2 threads on 2 cores, the idle pool's worker spins while the other library works,
    and a re-factorisation of the reduced system ran 1.75x *slower* than on one thread on an
    otherwise idle machine (docs/incremental_ba.md §3.7)."""
    if n is None:
        yield
        return
    libs = [x for x in _find() if not scipy_only or "scipy.libs" in x[0]._name]
    old = []
    for lib, set_name, get_name in libs:
        try:
            old.append(int(getattr(lib, get_name)()))
            getattr(lib, set_name)(ctypes.c_int(int(n)))
        except Exception:  # pragma: no cover - best effort only
            old.append(None)
    try:
        yield
    finally:
        for (lib, set_name, _), k in zip(libs, old):
            if k is not None:
                getattr(lib, set_name)(ctypes.c_int(k))
