"""A small synthetic campaign + results folder for the sysid and report tests (no video, no detection).

The structure is an analytic 3-storey uniform shear frame (shakecam.simulate.structure,
f1 = 5.5 Hz, 2 % damping): 8 s of band-limited random table motion, then a short table jolt
(a Gaussian displacement pulse, which puts energy into all three modes) and a free vibration
to the end; sampled at 59.94 fps with 0.05 mm measurement noise. Every results file the
report reads is written in the contract layout: detections (raw, restored "gdd" and missed
samples), sync.json, poses.json, displacement.parquet (measured views, and optionally the
smoother's "fused" smoothed/filled rows with std columns), metrics.json (hit/miss table,
truth and LVDT errors computed by the library).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from shakecam.io import write_json, write_parquet
from shakecam.simulate import structure as st

FPS = 60000 / 1001
DURATION_S = 15.0
JOLT_S = 9.1
TAGS = {0: ("base-left", 0), 1: ("base-right", 0), 2: ("F1-left", 1), 3: ("F1-right", 1),
        4: ("F2-left", 2), 5: ("F2-right", 2), 6: ("F3-left", 3), 7: ("F3-right", 3)}
CAMERAS = ("cam1", "cam2")


def frame_motion(seed: int = 2):
    """(frame, Motion) of the test structure: random shaking, a jolt at JOLT_S, free vibration."""
    frame = st.uniform_frame(3, 1.0, 5.5, 0.02)
    b = st.band_limited_random(8.0, 1.0, 30.0, 0.3, seed=seed, start_s=1.0, end_s=DURATION_S, fs_hz=1000.0,
                               taper_s=0.3)
    u = (b.t_s - JOLT_S) / 0.008
    g = np.exp(-0.5 * u * u)
    amp, sig = 10.0, 0.008
    base = st.BaseMotion(b.t_s, b.displacement_mm + amp * g, b.velocity_mm_s - amp * u / sig * g,
                         b.acceleration_mm_s2 + amp * (u * u - 1) / sig ** 2 * g)
    return frame, st.simulate_response(frame, base)


def write_campaign(root: Path, frame) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "videos").mkdir(exist_ok=True)
    cams = {}
    for c in CAMERAS:
        (root / "videos" / f"{c}.mp4").write_bytes(b"")  # the steps under test never open the video
        cams[c] = {"video": f"videos/{c}.mp4", "exposure_s": 0.004,
                   "intrinsics": {"fx": 900.0, "fy": 900.0, "cx": 640.0, "cy": 360.0, "distortion": [0.0] * 5}}
    doc = {"name": "synth-report", "tag_family": "tag25h9", "tag_size_mm": 30.0, "cameras": cams,
           "sync": {"reference": "cam1", "method": "audio"}, "rest_window_s": [0.1, 0.9],
           "reference_tags": {str(10 + i): [float(x), float(y), 0.0] for i, (x, y) in
                              enumerate([(-200, -150), (-100, -150), (100, -150), (200, -150), (0, -250)])},
           "tracked_tags": {str(t): {"label": lab, "level": lv} for t, (lab, lv) in TAGS.items()},
           "motion_plane": {"point": [0.0, -100.0, 0.0], "normal": [0.0, 1.0, 0.0]},
           "lvdt": "reference/lvdt.csv"}
    (root / "campaign.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    (root / "truth").mkdir(exist_ok=True)
    write_json(frame.modes().to_json_dict(), root / "truth" / "modal.json")
    return root


def make_results(tmp: Path, seed: int = 2, fused: bool = True, gap_fraction: float = 0.03,
                 noise_mm: float = 0.05, metrics: bool = True) -> tuple[Path, Path]:
    """Write a campaign folder and its results folder under ``tmp``; returns (campaign_dir, results_dir)."""
    rng = np.random.default_rng(seed)
    frame, motion = frame_motion(seed)
    campaign = write_campaign(tmp / "campaign", frame)
    res = tmp / "results"
    n = int(DURATION_S * FPS)
    frames = np.arange(n)
    t = (frames + 0.5) / FPS
    x_lv = motion.displacement_mm(t)  # (n, 4) levels 0..3
    offsets = {"cam1": 0.0, "cam2": 0.2137}

    # truth motion (fine grid) for the displacement errors
    tt = np.arange(0.0, DURATION_S, 1e-3)
    xt = motion.displacement_mm(tt)
    truth = {tid: (tt, np.column_stack([xt[:, lv], np.zeros_like(tt), np.zeros_like(tt)]))
             for tid, (_, lv) in TAGS.items()}
    rows = []
    dets: dict[str, pd.DataFrame] = {}
    for ci, c in enumerate(CAMERAS):
        d_rows = []
        for tid, (_, lv) in TAGS.items():
            missed = rng.random(n) < gap_fraction * (1 + lv)  # upper levels blur more
            restored = missed & (rng.random(n) < 0.5)
            seen = ~missed | restored
            x = x_lv[:, lv] + rng.normal(0, noise_mm, n)
            y = rng.normal(0, noise_mm, n)
            z = rng.normal(0, noise_mm, n)
            rows.append(pd.DataFrame({"time_s": t[seen], "tag_id": tid, "view": c, "x_mm": x[seen], "y_mm": y[seen],
                                      "z_mm": z[seen], "source": "measured"}))
            u = 300.0 + 80 * tid + x[seen] * 0.9
            v = 600.0 - 120 * lv + 0 * u
            d_rows.append(pd.DataFrame({"frame": frames[seen], "time_s": t[seen] + offsets[c], "tag_id": tid,
                                        "u": u, "v": v, "decision_margin": 60.0,
                                        "source": np.where(restored[seen], "gdd", "raw")}))
        # reference tags: always seen
        for rt in range(10, 15):
            d_rows.append(pd.DataFrame({"frame": frames, "time_s": t + offsets[c], "tag_id": rt, "u": 200.0 + 60 * rt,
                                        "v": 650.0, "decision_margin": 80.0, "source": "raw"}))
        d = pd.concat(d_rows, ignore_index=True).sort_values(["frame", "tag_id"], kind="stable").reset_index(drop=True)
        d["tau_s"] = d["time_s"] - offsets[c]
        dets[c] = d
        write_parquet(d, res / "detections" / f"{c}.parquet")
        write_json({"camera": c, "fps": FPS, "fps_fraction": "60000/1001", "n_frames": n, "width": 1280,
                    "height": 720, "duration_s": n / FPS}, res / "stages" / "detect" / f"{c}.json")
    # multi-view rows: where either camera saw the tag (with less noise)
    for view in ("cam1+cam2", "all"):
        for tid, (_, lv) in TAGS.items():
            seen = rng.random(n) > gap_fraction * (1 + lv) * gap_fraction * 4
            rows.append(pd.DataFrame({"time_s": t[seen], "tag_id": tid, "view": view,
                                      "x_mm": x_lv[seen, lv] + rng.normal(0, noise_mm / 1.4, seen.sum()),
                                      "y_mm": rng.normal(0, noise_mm, seen.sum()),
                                      "z_mm": rng.normal(0, noise_mm, seen.sum()), "source": "measured",
                                      "n_views": 2}))
    measured = pd.concat(rows, ignore_index=True)
    write_parquet(measured.sort_values(["view", "tag_id", "time_s"], kind="stable").reset_index(drop=True),
                  res / "stages" / "measure" / "displacement.parquet")
    disp = measured
    if fused:
        fr = []
        for tid, (_, lv) in TAGS.items():
            filled = rng.random(n) < 0.02 * (1 + lv)
            # contiguous gaps: dilate
            filled = np.convolve(filled, np.ones(3), mode="same") > 0
            sd = np.where(filled, 0.3, 0.03)
            fr.append(pd.DataFrame({"time_s": t, "tag_id": tid, "view": "fused",
                                    "x_mm": x_lv[:, lv] + rng.normal(0, 1, n) * sd,
                                    "y_mm": rng.normal(0, 0.02, n), "z_mm": rng.normal(0, 0.02, n),
                                    "source": np.where(filled, "filled", "smoothed"),
                                    "x_std_mm": sd, "y_std_mm": sd, "z_std_mm": sd}))
        disp = pd.concat([measured] + fr, ignore_index=True)
        disp = disp.sort_values(["view", "tag_id", "time_s"], kind="stable").reset_index(drop=True)
        write_parquet(disp, res / "displacement.parquet")

    sync = {"cam1": {"offset_s": 0.0, "drift_ppm": 0.0, "confidence": 1.0},
            "cam2": {"offset_s": offsets["cam2"], "drift_ppm": 12.5, "confidence": 0.93,
                     "details": {"audio": {"offset_s": 0.2139, "drift_ppm": 12.5, "confidence": 0.93},
                                 "motion": {"offset_s": offsets["cam2"], "drift_ppm": 12.5, "rms_mm": 0.04,
                                            "n_samples": 850, "shift_std_s": 2e-5, "drift_std_ppm": 1.2}}}}
    write_json(sync, res / "sync.json")
    poses = {}
    for ci, c in enumerate(CAMERAS):
        ang = np.deg2rad(-20 + 40 * ci)
        # world -> camera: rows right, down, forward (looking at the frame from the -Y side)
        Rn = np.array([[np.cos(ang), np.sin(ang), 0.0], [0.0, 0.0, -1.0], [-np.sin(ang), np.cos(ang), 0.0]])
        centre = np.array([1500.0 * np.sin(ang), -1500.0 * np.cos(ang), 300.0])
        poses[c] = {"K": [[900.0, 0.0, 640.0], [0.0, 900.0, 360.0], [0.0, 0.0, 1.0]], "dist": [0.0] * 5,
                    "R": Rn.tolist(), "t": (-Rn @ centre).tolist(), "reprojection_rms_px": 0.05 + 0.02 * ci,
                    "residuals_px": {str(k): float(0.03 + 0.01 * ((k + ci) % 4)) for k in range(10, 15)},
                    "n_reference_tags": 5, "n_rest_frames": 48}
    write_json(poses, res / "poses.json")
    # an LVDT on its own clock, 200 Hz, 0.4 s late, with its own noise
    tl = np.arange(0.0, DURATION_S - 0.5, 0.005)
    xl = motion.displacement_mm(tl + 0.4)[:, 0] + rng.normal(0, 0.01, tl.size)
    (campaign / "reference").mkdir(exist_ok=True)
    pd.DataFrame({"time_s": tl, "displacement_mm": xl}).to_csv(campaign / "reference" / "lvdt.csv", index=False)

    if metrics:
        from shakecam.campaign import load_campaign
        from shakecam.evaluate import displacement_errors, sync_errors
        from shakecam.metrics import auto_windows, hit_miss_table, lvdt_comparison, base_displacement

        camp = load_campaign(campaign)
        infos = {c: {"fps": FPS, "n_frames": n, "height": 720} for c in CAMERAS}
        levels = {tid: lv for tid, (_, lv) in TAGS.items()}
        windows = auto_windows(disp, levels, (0.0, n / FPS))
        table = hit_miss_table(camp, dets, infos, sync, windows)
        tb, xb = base_displacement(disp, [0, 1])
        truth_sync = {"cam1": {"offset_s": 0.0, "drift_ppm": 0.0}, "cam2": {"offset_s": 0.2136, "drift_ppm": 11.0}}
        m = {"campaign": "synth-report", "detection": table,
             "sync": {c: {k: v for k, v in s.items() if k != "details"} for c, s in sync.items()},
             "poses": {c: {"reprojection_rms_px": p["reprojection_rms_px"], "n_reference_tags": 5}
                       for c, p in poses.items()},
             "n_reference_frames": n, "n_multiview_frames": n,
             "lvdt": lvdt_comparison(tb, xb, tl, xl, camp.rest_window_s),
             "truth": {"sync_error": sync_errors(sync, truth_sync),
                       "displacement_error": displacement_errors(disp, truth, n)}}
        if fused:
            from shakecam.fill_check import fill_metrics

            m["gap_filling"] = fill_metrics(disp, truth)
            # the virtual gap experiment's record as metrics.json holds it (its own run takes ~40 s)
            m["gap_filling"]["virtual_gaps"] = {
                "tag_id": 0, "view": "all", "axis": "x", "window_s": [6.0, 9.0],
                "medium": {"threshold_mm": 8.1, "n": 22, "model": "wna+base", "rmse_mm": 0.11, "max_abs_mm": 0.21,
                           "coverage_2sigma": 0.909, "mean_std_mm": 0.115, "gap_std_scale": 1.0,
                           "reference": "truth"},
                "severe": {"threshold_mm": 5.2, "n": 70, "model": "oscillators[5.2Hz]+base", "rmse_mm": 0.10,
                           "max_abs_mm": 0.24, "coverage_2sigma": 0.957, "mean_std_mm": 0.1, "gap_std_scale": 1.14,
                           "reference": "truth"}}
            vg = m["gap_filling"]["virtual_gaps"]
            other = {"tag_id": 1, "view": "all", "axis": "x",
                     "medium": {**vg["medium"], "coverage_2sigma": 1.0, "rmse_mm": 0.13},
                     "severe": {**vg["severe"], "coverage_2sigma": 0.871, "model": "wnj+base"}}
            vg["tags"] = {"0": {k: vg[k] for k in ("tag_id", "view", "axis", "medium", "severe")}, "1": other}
            vg["level"] = {"level": 1, "medium": {"n": 44, "n_tags": 2, "rmse_mm": 0.1204, "max_abs_mm": 0.21,
                                                   "coverage_2sigma": 0.9545, "mean_std_mm": 0.115},
                           "severe": {"n": 140, "n_tags": 2, "rmse_mm": 0.10, "max_abs_mm": 0.24,
                                      "coverage_2sigma": 0.914, "mean_std_mm": 0.1}}
        write_json(m, res / "metrics.json")
    return campaign, res
