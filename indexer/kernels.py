"""Whether and how the indexer's loops are compiled: by numba when it is importable and the
environment variable `VIEWFINDER_KERNEL` is not `numpy` (which forces the numpy paths,
for comparison), cached on disk (`cache=True`) and releasing the GIL. The service's
kernels (`viewfinder.service.search.hamming_kernel`) and the postings' decoding
(`viewfinder.storage.elias_fano`) follow the same switch."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

try:
    from numba import njit
except ImportError:  # every caller then takes its numpy path
    njit = None

#: Set to `numpy` to force the numpy paths.
KERNEL_VARIABLE = "VIEWFINDER_KERNEL"


def enabled() -> bool:
    """Whether numba is importable and `VIEWFINDER_KERNEL` does not ask for numpy."""
    return njit is not None and os.environ.get(KERNEL_VARIABLE, "").lower() != "numpy"


def compiled(function: Callable[..., Any], fastmath: Any = False) -> Callable[..., Any]:
    """`function` compiled (with numba's `fastmath` flags, when given), or itself when
    numba cannot be imported."""
    if njit is None:
        return function
    return njit(cache=True, nogil=True, fastmath=fastmath)(function)
