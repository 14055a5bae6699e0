"""Small numerical helpers shared by the estimators."""

from __future__ import annotations

import numpy as np


def normalize_rows(a: np.ndarray) -> np.ndarray:
    """Rows (last axis) of ``a`` (..., d) scaled to unit norm; zero rows stay zero."""
    n = np.sqrt(np.einsum("...i,...i->...", a, a))[..., None]
    return a / np.where(n > 0, n, 1.0)
