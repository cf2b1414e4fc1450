"""One BLAS thread for the stability analysis, which multiplies thousands of small matrices."""

from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Iterator


def _openblas_handles() -> list[tuple[ctypes.CDLL, str]]:
    """The loaded OpenBLAS libraries and their thread-count function suffix (Linux only)."""
    handles = []
    try:
        with open("/proc/self/maps", encoding="utf-8") as maps:
            paths = {line.split()[-1] for line in maps if "openblas" in line.lower() and ".so" in line}
    except OSError:
        return handles
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for suffix in ("64_", "_64_", "", "_"):
            if hasattr(lib, f"scipy_openblas_set_num_threads{suffix}") and hasattr(
                lib, f"scipy_openblas_get_num_threads{suffix}"
            ):
                handles.append((lib, suffix))
                break
            if suffix == "" and hasattr(lib, "openblas_set_num_threads"):
                handles.append((lib, "plain"))
                break
    return handles


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the block with OpenBLAS limited to one thread, restoring the previous counts afterwards.

    The analysis multiplies thousands of matrices of size 7 to 36. On the 2-core target machines
    OpenBLAS's thread hand-off costs ten times the arithmetic at that size (an 18 x 18 ``expm``: 60 us on
    one thread, 180 us on two), and under ``pytest -n 2`` the workers oversubscribe the cores. This is
    what ``threadpoolctl`` does, without the dependency; where the library cannot be found it does nothing.

    Yields
    ------
    None
        Nothing; the limit holds inside the ``with`` block.
    """
    saved = []
    for lib, suffix in _openblas_handles():
        if suffix == "plain":
            get, put = lib.openblas_get_num_threads, lib.openblas_set_num_threads
        else:
            get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}")
            put = getattr(lib, f"scipy_openblas_set_num_threads{suffix}")
        get.restype = ctypes.c_int
        put.argtypes = [ctypes.c_int]
        saved.append((put, int(get())))
        put(1)
    try:
        yield
    finally:
        for put, count in saved:
            put(count)
