"""Video transfer curves: linear light <-> the encoded signal. One home for the camera (the
simulator's image formation) and the measurement (restoration, the survey's linear-light fit)."""

from __future__ import annotations

import numpy as np


def bt709_oetf(linear: np.ndarray) -> np.ndarray:
    """BT.709 camera transfer curve: linear light [0, 1] -> signal V [0, 1] (same shape)."""
    L = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(L < 0.018, 4.5 * L, 1.099 * np.power(L, 0.45) - 0.099)


def bt709_inverse_oetf(v: np.ndarray) -> np.ndarray:
    """Inverse of :func:`bt709_oetf`: signal V [0, 1] -> linear light (same shape)."""
    V = np.clip(np.asarray(v, dtype=np.float64), 0.0, 1.0)
    return np.where(V < 0.081, V / 4.5, np.power((V + 0.099) / 1.099, 1.0 / 0.45))
