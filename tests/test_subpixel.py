"""The template fit of shakecam.subpixel against exact renders of a tag at known positions."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from shakecam.detect import DetectorConfig, detect_frame
from shakecam.subpixel import TemplateFitSettings, projective_centre, refine_corners, refine_corners_ecc

sys.path.insert(0, str(Path(__file__).parent))
from synth_tags import SynthTag, _render_tag, _tag_fine  # noqa: E402


def _render(cell_px: int, u0: float, v0: float, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    frame = np.full((200, 240), 128.0, np.float32)
    tag = SynthTag(tag_id=3, u0_px=u0, v0_px=v0, cell_px=cell_px)
    _render_tag(frame, _tag_fine(3, cell_px, 2), tag, np.array([u0]), np.array([v0]), 2)
    frame += np.random.default_rng(seed).normal(0.0, noise, frame.shape).astype(np.float32)
    return np.clip(np.round(frame), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("cell_px", [4, 5, 10])
def test_template_fit_removes_pixel_locking(cell_px):
    """Swept over 20 sub-pixel offsets, the detector's centre locks by >= 0.09 px peak-to-peak
    (measured 0.11-0.22); the refined one by < 0.06 px (measured 0.035-0.04; 0.056 on 10 px
    cells, where ``max_px_per_cell`` caps the template at 2.4x the image's resolution)."""
    detector, refined = [], []
    for i, du in enumerate(np.arange(20) / 20):
        u0, v0 = 100.0 + du, 80.0 + 0.37 * du
        gray = _render(cell_px, u0, v0, noise=2.0, seed=i)
        raw = [o for o in detect_frame(gray, DetectorConfig(subpixel="none")) if o.tag_id == 3]
        fit = [o for o in detect_frame(gray, DetectorConfig()) if o.tag_id == 3]
        assert len(raw) == 1 and len(fit) == 1 and fit[0].refined and not raw[0].refined
        detector.append([raw[0].u - u0, raw[0].v - v0])
        refined.append([fit[0].u - u0, fit[0].v - v0])
    detector, refined = np.array(detector), np.array(refined)
    assert np.ptp(detector[:, 0]) > 0.09
    assert np.ptp(refined[:, 0]) < 0.06 and np.ptp(refined[:, 1]) < 0.06
    assert np.abs(refined.mean(axis=0)).max() < 0.03
    assert np.abs(refined).max() < 0.05


def test_projective_centre_is_the_image_of_the_centre():
    import cv2

    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)
    H = np.array([[40.0, 3.0, 100.0], [-2.0, 35.0, 50.0], [0.002, -0.003, 1.0]])
    quad = cv2.perspectiveTransform(square.reshape(-1, 1, 2), H).reshape(4, 2)
    centre = cv2.perspectiveTransform(np.array([[[0.5, 0.5]]]), H).reshape(2)
    np.testing.assert_allclose(projective_centre(quad), centre, atol=1e-9)
    assert np.linalg.norm(quad.mean(axis=0) - centre) > 0.02  # the mean of corners is not it (0.033 px)


def test_failed_fits_keep_the_detectors_corners():
    gray = _render(5, 100.3, 80.6)
    obs = [o for o in detect_frame(gray, DetectorConfig(subpixel="none")) if o.tag_id == 3][0]
    assert refine_corners(gray, obs.corners, "tag25h9", 3) is not None
    # the wrong code: the fit's correlation falls below the threshold
    assert refine_corners(gray, obs.corners, "tag25h9", 4, TemplateFitSettings(min_correlation=0.95)) is None
    # a blank image: nothing to fit
    assert refine_corners(np.full_like(gray, 128), obs.corners, "tag25h9", 3) is None
    # no OpenCV dictionary for this family
    assert refine_corners(gray, obs.corners, "tagStandard41h12", 3) is None
    # a start far off: the corner shift bound rejects whatever it converges to
    assert refine_corners(gray, obs.corners + 4.0, "tag25h9", 3, TemplateFitSettings(max_corner_shift_px=1.0)) is None


@pytest.mark.parametrize("family", ["tag16h5", "tag36h11"])
def test_template_fit_on_other_families(family):
    """The template's geometry (border and code cells) is right for the other families: an
    exact render of each, placed at sub-pixel offsets, is refined to within 0.05 px."""
    import cv2

    from shakecam.subpixel import ARUCO_DICTIONARIES

    d = cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[family])
    cells, cell_px, S = d.markerSize + 2, 5, 8
    marker = cv2.aruco.generateImageMarker(d, 7, cells * cell_px * S, borderBits=1)
    fine = cv2.copyMakeBorder(marker, 2 * cell_px * S, 2 * cell_px * S, 2 * cell_px * S, 2 * cell_px * S,
                              cv2.BORDER_CONSTANT, value=255).astype(np.float32)
    side_fine = fine.shape[0]
    errs = []
    for i, du in enumerate(np.arange(10) / 10):
        u0, v0 = 100.0 + du, 90.0 + 0.3 * du  # the tag's centre, OpenCV convention
        canvas = np.full((200 * S, 220 * S), 128.0, np.float32)
        # top-left of the fine image in fine pixels: centre - half size, pixel centres at +0.5
        x0 = int(round((u0 + 0.5) * S - side_fine / 2))
        y0 = int(round((v0 + 0.5) * S - side_fine / 2))
        canvas[y0:y0 + side_fine, x0:x0 + side_fine] = fine
        u_true = (x0 + side_fine / 2) / S - 0.5
        v_true = (y0 + side_fine / 2) / S - 0.5
        gray = cv2.resize(canvas, (220, 200), interpolation=cv2.INTER_AREA)
        gray = np.clip(np.round(gray + np.random.default_rng(i).normal(0, 2, gray.shape)), 0, 255).astype(np.uint8)
        obs = [o for o in detect_frame(gray, DetectorConfig(family=family)) if o.tag_id == 7]
        assert len(obs) == 1 and obs[0].refined
        errs.append([obs[0].u - u_true, obs[0].v - v_true])
    errs = np.array(errs)
    assert np.abs(errs).max() < 0.05, errs


@pytest.mark.parametrize("cell_px", [4, 5, 10])
def test_fast_fit_matches_the_ecc_fit(cell_px):
    """The inverse-compositional fit (``refine_corners``) and OpenCV's ECC (``refine_corners_ecc``,
    the fit it replaced, template blur 0.5 px) fit the same tag: from the detector's corners,
    over 20 sub-pixel offsets with noise 2, their centres agree within 0.015 px (measured max
    0.002 / 0.003 / 0.008 px for 28 / 35 / 70 px tags) and both are within 0.05 px of the truth
    (measured 0.021-0.028)."""
    diffs, errs_ic, errs_ecc = [], [], []
    for i, du in enumerate(np.arange(20) / 20):
        u0, v0 = 100.0 + du, 80.0 + 0.37 * du
        gray = _render(cell_px, u0, v0, noise=2.0, seed=i)
        obs = [o for o in detect_frame(gray, DetectorConfig(subpixel="none")) if o.tag_id == 3][0]
        fast = refine_corners(gray, obs.corners, "tag25h9", 3)
        ecc = refine_corners_ecc(gray, obs.corners, "tag25h9", 3)
        assert fast is not None and ecc is not None
        c_fast, c_ecc = projective_centre(fast), projective_centre(ecc)
        diffs.append(c_fast - c_ecc)
        errs_ic.append(c_fast - [u0, v0])
        errs_ecc.append(c_ecc - [u0, v0])
    assert np.abs(diffs).max() < 0.015, np.abs(diffs).max()
    assert np.abs(errs_ic).max() < 0.05 and np.abs(errs_ecc).max() < 0.05
    # the fast fit's pixel locking is no larger than ECC's (+ 0.005 px; measured 0.041 / 0.041 / 0.048
    # vs 0.040 / 0.042 / 0.056)
    assert np.ptp(np.array(errs_ic)[:, 0]) < np.ptp(np.array(errs_ecc)[:, 0]) + 0.005


def test_fit_from_a_warm_start_converges_to_the_same_corners():
    """``start``: a fit started from other corners (the previous frame's fit, moved) ends where
    a fit run to full convergence does, within ``converged_px`` (0.005 px; measured 0.0003-0.003),
    as the fit from the detector's corners does; a start far off is rejected."""
    gray = _render(5, 100.3, 80.6, noise=2.0, seed=1)
    obs = [o for o in detect_frame(gray, DetectorConfig(subpixel="none")) if o.tag_id == 3][0]
    settings = TemplateFitSettings()
    tight = refine_corners(gray, obs.corners, "tag25h9", 3, TemplateFitSettings(converged_px=1e-5))
    ref = refine_corners(gray, obs.corners, "tag25h9", 3)
    np.testing.assert_allclose(ref, tight, atol=settings.converged_px)
    rng = np.random.default_rng(0)
    for _ in range(5):
        start = ref + rng.normal(0.0, 0.1, ref.shape)
        warm = refine_corners(gray, obs.corners, "tag25h9", 3, start=start)
        assert warm is not None
        np.testing.assert_allclose(warm, tight, atol=settings.converged_px)
    # a start 20 px off (where a neighbour would be): rejected, whatever it converges to
    assert refine_corners(gray, obs.corners, "tag25h9", 3, start=ref + [20.0, 0.0]) is None


def test_fits_give_the_same_bits_whatever_the_callers_blas_threads():
    # OpenBLAS sums the fit's (10 x 10^4) products in an order set by its thread count: one
    # detection in 36401 of the demo moved by 4e-10 px between two runs, and DVC reran every
    # stage after detect. detect_video pins one thread (shakecam.blas); here the fit itself,
    # which differs between 1 and 2 threads in about a third of these cases without the pin.
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    from shakecam import subpixel
    from shakecam.blas import one_blas_thread

    rng = np.random.default_rng(0)
    code = subpixel._code_image("tag36h11", 5, 8, 16)  # 96 px, the border's corners at 15.5 / 79.5
    border = np.float32([[[15.5, 15.5], [79.5, 15.5], [79.5, 79.5], [15.5, 79.5]]])
    differ_unpinned = fitted = 0
    for _ in range(12):
        off, side = rng.uniform(80, 120, 2), rng.uniform(25, 60)
        dst = np.float32([off, off + [side, rng.uniform(-2, 2)], off + [side + rng.uniform(-2, 2), side], off + [0, side]])
        H = cv2.getPerspectiveTransform(np.float32([[0, 0], [96, 0], [96, 96], [0, 96]]), dst)
        img = cv2.GaussianBlur(cv2.warpPerspective(code, H, (240, 240), borderValue=255), (0, 0), 1.0)
        img = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
        start = cv2.perspectiveTransform(border, H)[0].astype(float) + rng.normal(0, 0.5, (4, 2))
        pinned, unpinned = [], []
        for n_threads in (1, 2):
            with threadpool_limits(limits=n_threads, user_api="blas"):
                subpixel._alignment.cache_clear()
                out = refine_corners(img, start, "tag36h11", 5)
                unpinned.append(None if out is None else out.tobytes())
                subpixel._alignment.cache_clear()
                with one_blas_thread():
                    out = refine_corners(img, start, "tag36h11", 5)
                pinned.append(None if out is None else out.tobytes())
        assert pinned[0] == pinned[1]
        fitted += pinned[0] is not None
        differ_unpinned += unpinned[0] != unpinned[1]
    assert fitted >= 9
    blas = [i for i in threadpool_info() if i["user_api"] == "blas"]
    if blas and blas[0]["num_threads"] > 1:  # the control: without the pin the bits do move here
        assert differ_unpinned > 0

