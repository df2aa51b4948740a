"""Feature arrays phi(s, a): their distinct rows.

C_theta1 sees a pair only through phi (eq. 7), so pairs with the same row are one input to it.
"""

from __future__ import annotations

import numpy as np


def unique_rows(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index of the first occurrence of each distinct row, distinct row of each row) of an [n, F]
    array; rows are compared byte for byte."""
    flat = np.ascontiguousarray(features)
    if len(flat) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    keys = flat.view(np.dtype((np.void, flat.dtype.itemsize * flat.shape[1]))).reshape(-1)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1)
