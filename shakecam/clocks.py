"""Camera clocks and time stamps (docs/campaign-format.md, section Clocks). One home for the definitions."""

from __future__ import annotations

import numpy as np


def exposure_mid_tau_s(frame, row_px, fps: float, exposure_s: float, readout_s: float, height_px: int) -> np.ndarray:
    """Camera-clock time of the middle of the exposure of ``row_px`` in ``frame``.

    Frame k starts its exposure at k / fps; with a rolling shutter, row r starts
    ``readout_s * r / height_px`` later. Shapes: frame (N,), row_px (N,) -> (N,) seconds.
    """
    frame = np.asarray(frame, dtype=float)
    row = np.clip(np.asarray(row_px, dtype=float), 0.0, height_px - 1.0)
    return frame / fps + 0.5 * exposure_s + readout_s * row / height_px


def to_reference_s(tau_s, offset_s: float, drift_ppm: float) -> np.ndarray:
    """Reference-clock time ``t = offset_s + tau * (1 + drift_ppm * 1e-6)`` of camera-clock times (N,)."""
    return offset_s + np.asarray(tau_s, dtype=float) * (1.0 + drift_ppm * 1e-6)


def to_camera_s(t_s, offset_s: float, drift_ppm: float) -> np.ndarray:
    """Inverse of :func:`to_reference_s`."""
    return (np.asarray(t_s, dtype=float) - offset_s) / (1.0 + drift_ppm * 1e-6)
