"""The one JIT decorator of the numerical cores.

All cores are written as plain Python loops over episodes ``i in range(N)`` on float64 arrays and
compiled with numba, so that a node (N = 1) and the batch runner (N = population) run the very same
machine code. ``EBIKE_ABS_NO_JIT=1`` runs them as plain Python (slow; for debugging).
"""

import os

import numba

JIT_DISABLED = os.environ.get('EBIKE_ABS_NO_JIT') == '1'


def njit(function):
    """Compile ``function`` in nopython mode with an on-disk cache (identity when disabled)."""
    if JIT_DISABLED:
        return function
    return numba.njit(cache=True, nogil=True)(function)


def njit_parallel(function):
    """Like :func:`njit`, with ``numba.prange`` loops spread over the machine's cores."""
    if JIT_DISABLED:
        return function
    return numba.njit(cache=True, nogil=True, parallel=True)(function)


prange = range if JIT_DISABLED else numba.prange
