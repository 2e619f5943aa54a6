"""The header of one ``.npy`` member of an ``.npz``: what an array declares before it is read."""

from __future__ import annotations

import numpy as np

__all__ = ["npy_header"]


def npy_header(fh) -> tuple[tuple[int, ...], bool, np.dtype]:
    """``(shape, fortran_order, dtype)`` from an open ``.npy`` stream positioned at its start
    (left just past the header), so a caller can check the declared size before reading data.

    Raises:
        ValueError: not an ``.npy`` header.
    """
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(fh)
    return np.lib.format.read_array_header_2_0(fh)
