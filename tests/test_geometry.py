"""Tests of shakecam.geometry on synthetic cameras with exact projections."""

from __future__ import annotations

import time

import numpy as np
import pytest

import conftest

from shakecam.errors import CampaignError
from shakecam.geometry import (
    CameraModel,
    project_points,
    ray_plane_intersection,
    solve_pose,
    triangulate_dlt,
    undistort_points,
)

K = np.array([[1400.0, 0.0, 960.0], [0.0, 1400.0, 540.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.25, 0.08, 0.001, -0.0005, -0.01])
NO_DIST = np.zeros(5)


def look_at(centre_mm, target_mm, dist=DIST) -> CameraModel:
    return conftest.look_at(centre_mm, target_mm, K, dist)


def rig(dist=DIST) -> list[CameraModel]:
    target = [0.0, 0.0, 800.0]
    return [
        look_at([-1500.0, -3000.0, 1000.0], target, dist),
        look_at([1800.0, -2800.0, 1200.0], target, dist),
        look_at([200.0, -3500.0, 2200.0], target, dist),
    ]


def scene_points(rng, n=200) -> np.ndarray:
    """Points in a 1.2 m x 0.6 m x 1.6 m box around the frame, mm."""
    return rng.uniform([-600.0, -300.0, 0.0], [600.0, 300.0, 1600.0], size=(n, 3))


def test_camera_model_basics_and_json():
    cam = rig()[0]
    P = cam.projection_matrix()
    assert P.shape == (3, 4)
    np.testing.assert_allclose(cam.centre_mm(), [-1500.0, -3000.0, 1000.0], atol=1e-9)
    # P maps the centre to zero.
    np.testing.assert_allclose(P @ np.append(cam.centre_mm(), 1.0), 0.0, atol=1e-6)
    back = CameraModel.from_json_dict(cam.to_json_dict())
    for name in ("K", "dist", "R", "t"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cam, name))
    bad = cam.to_json_dict()
    del bad["R"]
    with pytest.raises(CampaignError, match="poses.json: cam1.R: missing"):
        CameraModel.from_json_dict(bad, file="poses.json", field_prefix="cam1.")
    bad = cam.to_json_dict()
    bad["K"] = [[1, 0], [0, 1]]
    with pytest.raises(CampaignError, match="cam1.K"):
        CameraModel.from_json_dict(bad, file="poses.json", field_prefix="cam1.")
    with pytest.raises(ValueError, match="R: not a rotation"):
        CameraModel(K, DIST, 2 * np.eye(3), np.zeros(3))


def test_undistort_project_round_trip():
    rng = np.random.default_rng(1)
    cam = rig()[1]
    xyz = scene_points(rng, 2000)
    uv = project_points(xyz, cam)
    assert np.all((uv > -50) & (uv < [1970, 1130]))
    und = undistort_points(uv, cam.K, cam.dist)
    # The undistorted pixels are the ideal pinhole projections.
    hom = xyz @ cam.projection_matrix()[:, :3].T + cam.projection_matrix()[:, 3]
    ideal = hom[:, :2] / hom[:, 2:]
    assert np.max(np.abs(und - ideal)) < 1e-4
    # Whole-image grid, image corners included: forward(undistort(uv)) == uv.
    grid = np.stack(np.meshgrid(np.linspace(0, 1919, 60), np.linspace(0, 1079, 40)), -1)
    grid = grid.reshape(-1, 2)
    und = undistort_points(grid, K, DIST)
    ident = CameraModel(K, DIST, np.eye(3), np.zeros(3))
    rays = np.column_stack([(und - K[:2, 2]) / K[0, 0], np.ones(len(und))]) * 1000.0
    assert np.max(np.abs(project_points(rays, ident) - grid)) < 1e-4
    # NaN rows pass through; no distortion is the identity.
    uv_nan = uv[:5].copy()
    uv_nan[2] = np.nan
    out = undistort_points(uv_nan, K, DIST)
    assert np.all(np.isnan(out[2])) and np.all(np.isfinite(out[[0, 1, 3, 4]]))
    np.testing.assert_array_equal(undistort_points(uv[:5], K, NO_DIST), uv[:5])
    xyz_nan = xyz[:3].copy()
    xyz_nan[1, 0] = np.nan
    assert np.isnan(project_points(xyz_nan, cam)[1]).all()


@pytest.mark.parametrize("dist", [NO_DIST, DIST], ids=["pinhole", "distorted"])
def test_solve_pose_exact_and_noisy(dist):
    rng = np.random.default_rng(2)
    cam = rig(dist)[0]
    # Reference tags on the table plate and a wall: two planes, 24 points.
    plate = np.column_stack([rng.uniform(-700, 700, 12), rng.uniform(-400, 400, 12), np.zeros(12)])
    wall = np.column_stack([rng.uniform(-700, 700, 12), np.full(12, 500.0), rng.uniform(100, 1800, 12)])
    xyz = np.vstack([plate, wall])
    uv = project_points(xyz, cam)
    res = solve_pose(xyz, uv, K, dist)
    assert res.n_points == 24 and res.inliers.all()
    assert res.rms_px < 1e-6
    np.testing.assert_allclose(res.camera.R, cam.R, atol=1e-6)
    np.testing.assert_allclose(res.camera.t, cam.t, atol=1e-6)

    # 0.1 px noise: the pose is the least-squares optimum (rms below the truth's),
    # good to ~1 mm in position and < 1 mrad in rotation (rotation and translation
    # are strongly coupled with a ~1.2 m target at 3.5 m).
    noisy = uv + rng.normal(0.0, 0.1, uv.shape)
    res = solve_pose(xyz, noisy, K, dist)
    assert 0.05 < res.rms_px < 0.15
    truth_rms = np.sqrt(np.mean(np.sum((uv - noisy) ** 2, axis=1)))
    assert res.rms_px <= truth_rms
    angle = np.arccos(np.clip((np.trace(res.camera.R.T @ cam.R) - 1) / 2, -1, 1))
    assert angle < 1e-3
    assert np.linalg.norm(res.camera.centre_mm() - cam.centre_mm()) < 3.0


def test_solve_pose_planar_outliers_nan_and_errors():
    rng = np.random.default_rng(3)
    cam = rig()[2]
    xyz = np.column_stack([rng.uniform(-700, 700, 30), rng.uniform(-400, 400, 30), np.zeros(30)])
    uv = project_points(xyz, cam) + rng.normal(0, 0.2, (30, 2))
    uv[[3, 11]] += [40.0, -25.0]  # two gross mis-detections
    uv[7] = np.nan
    res = solve_pose(xyz, uv, K, DIST)
    assert not res.inliers[3] and not res.inliers[11] and not res.inliers[7]
    assert res.n_points == 27 and np.isnan(res.residuals_px[7])
    assert res.residuals_px[3] > 20 and res.rms_px < 0.4
    np.testing.assert_allclose(res.camera.centre_mm(), cam.centre_mm(), atol=10.0)

    # Exactly 4 coplanar points work.
    sq = np.array([[-500.0, -300, 0], [500, -300, 0], [500, 300, 0], [-500, 300, 0]])
    res4 = solve_pose(sq, project_points(sq, cam), K, DIST)
    np.testing.assert_allclose(res4.camera.t, cam.t, atol=1e-5)

    with pytest.raises(ValueError, match=">= 4 points"):
        solve_pose(sq[:3], project_points(sq[:3], cam), K, DIST)
    line = np.column_stack([np.linspace(-500, 500, 6), np.zeros(6), np.zeros(6)])
    with pytest.raises(ValueError, match="collinear"):
        solve_pose(line, project_points(line, cam), K, DIST)
    with pytest.raises(ValueError, match="world points but"):
        solve_pose(xyz, uv[:10], K, DIST)


def test_ray_plane_intersection_exact():
    rng = np.random.default_rng(4)
    cam = rig()[0]
    # Tags moving in the plane y = 120 mm (the frame's face), normal along Y.
    xyz = np.column_stack([rng.uniform(-600, 600, 500), np.full(500, 120.0), rng.uniform(0, 1600, 500)])
    uv = project_points(xyz, cam)
    uv[10] = np.nan
    out = ray_plane_intersection(uv, cam, [0.0, 120.0, 0.0], [0.0, 2.5, 0.0])
    assert np.isnan(out[10]).all()
    ok = np.arange(500) != 10
    assert np.max(np.abs(out[ok] - xyz[ok])) < 1e-6
    # A plane behind the camera gives NaN.
    behind = ray_plane_intersection(uv[:3], cam, [0.0, -5000.0, 0.0], [0.0, 1.0, 0.0])
    assert np.isnan(behind).all()
    with pytest.raises(ValueError, match="plane_normal"):
        ray_plane_intersection(uv, cam, [0, 0, 0], [0, 0, 0])


@pytest.mark.parametrize("dist", [NO_DIST, DIST], ids=["pinhole", "distorted"])
def test_triangulate_dlt_exact_two_and_three_views(dist):
    rng = np.random.default_rng(5)
    cams = rig(dist)
    xyz = scene_points(rng, 1000)
    uv = np.stack([project_points(xyz, c) for c in cams])
    for views in ([0, 1], [0, 2], [0, 1, 2]):
        out, n, rms = triangulate_dlt(uv[views], [cams[i] for i in views])
        assert np.all(n == len(views))
        assert np.max(np.abs(out - xyz)) < 1e-6
        assert np.max(rms) < 1e-6


def test_triangulate_dlt_missing_views_and_noise():
    rng = np.random.default_rng(6)
    cams = rig()
    xyz = scene_points(rng, 600)
    uv = np.stack([project_points(xyz, c) for c in cams])
    uv[0, :100] = np.nan  # points 0-99: views 1, 2
    uv[1, 50:150] = np.nan  # points 50-99: view 2 only; 100-149: views 0, 2
    out, n, rms = triangulate_dlt(uv, cams)
    only_one = np.arange(50, 100)
    assert np.isnan(out[only_one]).all() and np.isnan(rms[only_one]).all()
    assert np.all(n[only_one] == 1)
    assert np.all(n[:50] == 2) and np.all(n[100:150] == 2) and np.all(n[150:] == 3)
    seen = np.setdiff1d(np.arange(600), only_one)
    assert np.max(np.abs(out[seen] - xyz[seen])) < 1e-6

    # 0.2 px noise: sub-millimetre 3D error at ~3.5 m, rms ~ noise.
    noisy = np.stack([project_points(xyz, c) for c in cams]) + rng.normal(0, 0.2, (3, 600, 2))
    out, n, rms = triangulate_dlt(noisy, cams)
    err = np.linalg.norm(out - xyz, axis=1)
    assert np.sqrt(np.mean(err**2)) < 1.0
    assert 0.05 < np.median(rms) < 0.3

    with pytest.raises(ValueError, match=">= 2 views"):
        triangulate_dlt(uv[:1], cams[:1])
    with pytest.raises(ValueError, match="cameras"):
        triangulate_dlt(uv, cams[:2])


def test_triangulate_dlt_speed_100k_points():
    rng = np.random.default_rng(7)
    cams = rig()
    xyz = scene_points(rng, 100_000)
    uv = np.stack([project_points(xyz, c) for c in cams])
    t0 = time.perf_counter()
    out, n, rms = triangulate_dlt(uv, cams)
    elapsed = time.perf_counter() - t0
    assert np.max(np.abs(out - xyz)) < 1e-5
    # Generous bound (shared, loaded CI cores): catches a per-point Python loop (minutes).
    assert elapsed < 10.0, f"triangulate_dlt took {elapsed:.2f} s for 100k points"


def test_triangulate_dlt_row_weights():
    """Weights of 1 change nothing; a coordinate off by 5 px with weight ~0 no longer pulls the point."""
    rng = np.random.default_rng(7)
    cams = rig()
    xyz = scene_points(rng, 200)
    uv = np.stack([project_points(xyz, c) for c in cams])
    ones = np.ones(uv.shape)
    np.testing.assert_array_equal(triangulate_dlt(uv, cams, row_weights=ones)[0], triangulate_dlt(uv, cams)[0])
    bad = uv.copy()
    bad[1, :, 0] += 5.0  # view 1's u is 5 px off
    err_plain = np.linalg.norm(triangulate_dlt(bad, cams)[0] - xyz, axis=1)
    w = ones.copy()
    w[1, :, 0] = 1e-3
    err_w = np.linalg.norm(triangulate_dlt(bad, cams, row_weights=w)[0] - xyz, axis=1)
    assert np.median(err_plain) > 1.0 and np.max(err_w) < 0.05 * np.median(err_plain)
    with pytest.raises(ValueError, match="row_weights"):
        triangulate_dlt(uv, cams, row_weights=ones[:, :10])
