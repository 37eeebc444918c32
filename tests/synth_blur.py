"""Motion-blurred AprilTags rendered in linear light, with exact truth (restoration tests, bench).

A tag25h9 tag (``synth_tags._tag_fine``: 8x supersampled, white quiet zone) is
composited onto a textured background at ``n_sub`` sub-exposure positions and
averaged **in linear light** (reflectances: black 0.03, white 0.80; the background's
8-bit texture linearised by the inverse BT.709 curve), then gets Gaussian noise in
linear light (read + shot), then the BT.709 transfer curve and 8-bit rounding
(full-range codes, what ``iter_gray_frames`` returns).

Truth, OpenCV pixel convention: ``mid`` = the position at mid-exposure, ``streak_mid``
= the midpoint of the streak (the mean of the first and last positions); they agree
for a constant velocity, not under acceleration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth_tags import SynthTag, _render_tag, _tag_fine, background

BLACK, WHITE = 0.03, 0.80


def bt709_oetf(L: np.ndarray) -> np.ndarray:
    L = np.clip(L, 0.0, 1.0)
    return np.where(L < 0.018, 4.5 * L, 1.099 * np.power(L, 0.45) - 0.099)


def bt709_inverse(V: np.ndarray) -> np.ndarray:
    V = np.clip(V, 0.0, 1.0)
    return np.where(V < 0.081, V / 4.5, np.power((V + 0.099) / 1.099, 1 / 0.45))


_FINES: dict[tuple[int, int], np.ndarray] = {}


def _fine_linear(tag_id: int, cell_px: int) -> np.ndarray:
    key = (tag_id, cell_px)
    if key not in _FINES:
        f = _tag_fine(tag_id, cell_px, 2)
        _FINES[key] = (BLACK + (WHITE - BLACK) * f / 255.0).astype(np.float32)
    return _FINES[key]


@dataclass
class BlurTruth:
    """Truth of one rendered tag: positions (px), blur vector (px over the exposure)."""

    tag_id: int
    mid: np.ndarray  # (2,) centre at mid-exposure
    streak_mid: np.ndarray  # (2,) midpoint of the streak
    blur_px: np.ndarray  # (2,) last minus first position
    side_px: float


def render_blurred(tags, width: int, height: int, rng: np.random.Generator, noise: float = 0.004,
                   n_sub: int | None = None, bg_seed: int | None = None) -> tuple[np.ndarray, list[BlurTruth]]:
    """Render blurred tags on one frame.

    Parameters
    ----------
    tags : list of (tag_id, cell_px, centre (2,), blur (2,), accel_frac)
        ``centre`` is the mid-exposure position; the position over the exposure
        fraction s in [0, 1] is ``centre + blur * (s - 0.5) + accel_frac * blur * (s - 0.5)**2``
        (``accel_frac`` = 0: constant velocity; otherwise the streak midpoint is
        ``centre + accel_frac * blur / 4``, not the mid-exposure position).
    width, height : int
    rng : numpy.random.Generator
    noise : float
        Read-noise sigma in linear units (shot noise 0.6 x that at full white added).
    n_sub : int, optional
        Sub-exposure renders (default 3 per px of the longest streak, at least 16).

    Returns
    -------
    gray : np.ndarray
        (height, width) uint8.
    truths : list of BlurTruth
    """
    bg_rng = np.random.default_rng(bg_seed) if bg_seed is not None else rng
    frame = bt709_inverse(background(width, height, bg_rng) / 255.0).astype(np.float32)
    truths = []
    longest = max(float(np.hypot(*np.asarray(b, float))) for _, _, _, b, _ in tags)
    n = n_sub or max(16, int(np.ceil(3 * longest)))
    s = (np.arange(n) + 0.5) / n
    for tag_id, cell_px, centre, blur, accel in tags:
        c = np.asarray(centre, float)
        b = np.asarray(blur, float)
        q = (s - 0.5) + accel * (s - 0.5) ** 2
        u = c[0] + b[0] * q
        v = c[1] + b[1] * q
        t = SynthTag(tag_id=tag_id, u0_px=c[0], v0_px=c[1], cell_px=cell_px)
        _render_tag(frame, _fine_linear(tag_id, cell_px), t, u, v, 2)
        q_ends = np.array([-0.5, 0.5]) + accel * 0.25
        ends = c[None, :] + q_ends[:, None] * b[None, :]
        truths.append(BlurTruth(tag_id, c, ends.mean(axis=0), ends[1] - ends[0], t.edge_px))
    sig = np.sqrt(noise ** 2 + (0.6 * noise) ** 2 * frame / WHITE)
    frame = frame + sig * rng.standard_normal(frame.shape).astype(np.float32)
    gray = np.clip(np.rint(255.0 * bt709_oetf(frame)), 0, 255).astype(np.uint8)
    return gray, truths
