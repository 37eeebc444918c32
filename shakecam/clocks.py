"""Camera clocks and time stamps (docs/campaign-format.md, section Clocks). One home for the definitions."""

from __future__ import annotations

import numpy as np


def frame_clock(info: dict):
    """A camera's frame clock from its video facts (stages/detect/<camera>.json as read by
    shakecam.layout): the frames' start times (N,) where the file's time stamps are not k / fps
    (a variable frame rate, dropped frames), else the frame rate."""
    times = info.get("frame_start_s")
    return info["fps"] if times is None else times


def frame_start_s(frame, clock) -> np.ndarray:
    """Camera-clock start of exposure of ``frame`` (N,), s: ``frame / clock`` for a frame rate,
    else the frames' start times ``clock`` (M,) interpolated (fractional frames) and continued
    past the ends at the mean frame interval."""
    frame = np.asarray(frame, dtype=float)
    if np.ndim(clock) == 0:
        return frame / clock
    times = np.asarray(clock, dtype=float)
    if times.size < 2:
        return frame * 0.0 + (times[0] if times.size else 0.0)
    period = (times[-1] - times[0]) / (times.size - 1)
    k = np.arange(times.size)
    out = np.interp(frame, k, times)
    out = np.where(frame < 0, times[0] + frame * period, out)
    return np.where(frame > k[-1], times[-1] + (frame - k[-1]) * period, out)


def exposure_mid_tau_s(frame, row_px, clock, exposure_s: float, readout_s: float, height_px: int) -> np.ndarray:
    """Camera-clock time of the middle of the exposure of ``row_px`` in ``frame``.

    Frame k starts its exposure at :func:`frame_start_s` (``k / fps`` where ``clock`` is the
    frame rate); with a rolling shutter, row r starts ``readout_s * r / height_px`` later.
    Shapes: frame (N,), row_px (N,) -> (N,) seconds.
    """
    row = np.clip(np.asarray(row_px, dtype=float), 0.0, height_px - 1.0)
    return frame_start_s(frame, clock) + 0.5 * exposure_s + readout_s * row / height_px


def to_reference_s(tau_s, offset_s: float, drift_ppm: float) -> np.ndarray:
    """Reference-clock time ``t = offset_s + tau * (1 + drift_ppm * 1e-6)`` of camera-clock times (N,)."""
    return offset_s + np.asarray(tau_s, dtype=float) * (1.0 + drift_ppm * 1e-6)


def to_camera_s(t_s, offset_s: float, drift_ppm: float) -> np.ndarray:
    """Inverse of :func:`to_reference_s`."""
    return (np.asarray(t_s, dtype=float) - offset_s) / (1.0 + drift_ppm * 1e-6)
