"""The simulator: synthetic campaigns in the contract format, with their truth.

:func:`simulate_campaign` turns a named scenario (:data:`SCENARIOS`) into a
complete campaign folder (docs/campaign-format.md)::

    <out_dir>/
      campaign.yaml
      videos/<camera>.mp4        H.264 (luma, limited range) + AAC 48 kHz mono
      reference/lvdt.csv         table base along X, on the LVDT's own clock
      truth/motion.parquet       time_s (reference clock, 1 kHz), tag_id, x_mm, y_mm, z_mm
      truth/sync.json            {camera: {offset_s, drift_ppm}}
      truth/cameras.json         {camera: {K, dist, R, t}} world -> camera (true)
      truth/modal.json           the frame's modes
      truth/scene.json           everything else: tags, camera positions, acoustic
                                 delays, timeline, blur windows, LVDT clock, ...

Cameras are rendered in a process pool (one camera per process, 2 by default).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import yaml
from tqdm import tqdm

from ..io import atomic_path, write_json, write_parquet
from ..parallel import available_cores, map_processes
from . import audio, structure
from .render import CameraRenderer
from .scenarios import SCENARIOS, CameraParams, Scenario, get_scenario
from .scene import CameraBump, CameraSpec, build_scene, bump_rotation, camera_from_orbit, look_at
from .writer import CameraVideoWriter, audio_alignment_lag_samples

log = logging.getLogger(__name__)

__all__ = ["simulate_campaign", "SCENARIOS", "get_scenario", "build_world", "World", "frame_noise_rng"]


class World:
    """A scenario made concrete: structure, motion, cameras and scene.

    Attributes
    ----------
    scenario : Scenario
    frame : structure.ShearFrame
    base : structure.BaseMotion
    motion : structure.Motion
        Absolute X motion of levels 0..n on the reference clock.
    cameras : list[CameraSpec]
    scene : Scene
    """

    def __init__(self, scenario: Scenario):
        self.scenario = sc = scenario
        self.frame = sc.frame()
        self.base = sc.excitation()
        self.motion = structure.simulate_response(self.frame, self.base)
        if sc.impacts:
            self.motion = structure.add_impacts(self.frame, self.motion, sc.impacts)
        rng = np.random.default_rng(np.random.SeedSequence([sc.seed, 1]))
        self.cameras = [_camera_spec(p, sc, rng) for p in sc.cameras]
        self.scene = build_scene(sc.geometry, sc.tag_family, sc.tag_size_mm, self.cameras, seed=sc.seed, source_mm=sc.source_mm)


def build_world(scenario: str | Scenario, seed: int = 0) -> World:
    """The deterministic world of a scenario (no files written)."""
    sc = get_scenario(scenario, seed) if isinstance(scenario, str) else scenario
    return World(sc)


def _camera_spec(p: CameraParams, sc: Scenario, rng: np.random.Generator) -> CameraSpec:
    """True camera from its design; the campaign.yaml errors are drawn from ``rng``."""
    pos = camera_from_orbit(p.target_mm, p.distance_mm, p.azimuth_deg, p.elevation_deg)
    R, t = look_at(pos, p.target_mm, p.roll_deg)
    K = np.array(
        [
            [p.f_px, 0.0, (p.width_px - 1) / 2 + p.principal_offset_px[0]],
            [0.0, p.f_px, (p.height_px - 1) / 2 + p.principal_offset_px[1]],
            [0.0, 0.0, 1.0],
        ]
    )
    fps = float(p.fps)
    n_frames = int(np.ceil((sc.record_end_s - p.offset_s) / (1.0 + p.drift_ppm * 1e-6) * fps)) + 1
    e = sc.intrinsics_error
    err = {
        "fx_rel": float(rng.uniform(-1, 1) * e["fx_rel"]),
        "fy_rel": float(rng.uniform(-1, 1) * e["fx_rel"]),
        "cx_px": float(rng.uniform(-1, 1) * e["cx_px"]),
        "cy_px": float(rng.uniform(-1, 1) * e["cx_px"]),
    }
    frame_times = None
    if p.frame_jitter_s > 0 or p.dropped_frames:
        # its own generator: a camera's clock does not move any other random draw of the world
        jitter = np.random.default_rng(np.random.SeedSequence([sc.seed, 7, int(p.name.encode().hex(), 16) % 2**32]))
        t_nom = np.arange(n_frames) / fps + p.frame_jitter_s * jitter.uniform(-1.0, 1.0, n_frames)
        t_nom = np.delete(t_nom, [k for k in p.dropped_frames if 0 < k < n_frames])
        frame_times = t_nom - t_nom[0]  # the camera's clock is 0 at its first written frame
        n_frames = len(frame_times)
    spec = CameraSpec(
        name=p.name, width_px=p.width_px, height_px=p.height_px, fps=p.fps, K=K, dist=np.asarray(p.dist, float), R=R, t_mm=t,
        exposure_s=p.exposure_s, rolling_shutter_readout_s=p.rolling_shutter_readout_s, offset_s=p.offset_s, drift_ppm=p.drift_ppm,
        n_frames=n_frames, full_well_e=p.full_well_e, read_noise_e=p.read_noise_e, exposure_gain=p.exposure_gain,
        audio_gain=p.audio_gain, audio_noise_std=p.audio_noise_std, intrinsics_error=err, frame_times_s=frame_times,
    )
    if p.bump_time_s is not None:
        # turned about its own centre: x_cam' = dR x_cam, so R' = dR R and t' = dR t (the centre
        # -R'^T t' = -R^T t stays); from the first frame whose exposure starts after the bump
        starts = spec.to_reference_s(spec.frame_start_tau_s(np.arange(n_frames)))
        first = int(np.searchsorted(starts, p.bump_time_s, side="left"))
        if not 0 < first < n_frames:
            raise ValueError(f"camera {p.name}: bump_time_s {p.bump_time_s} is outside its record")
        dR = bump_rotation(K, p.bump_shift_px, p.bump_roll_deg)
        spec.bump = CameraBump(float(p.bump_time_s), first, np.asarray(p.bump_shift_px, float), float(p.bump_roll_deg),
                               dR @ R, dR @ t)
    return spec


# --------------------------------------------------------------------------- per-camera worker


def frame_noise_rng(seed: int, cam_index: int, k: int) -> np.random.Generator:
    """The sensor-noise generator of frame ``k`` of camera ``cam_index`` (random access, order independent)."""
    return np.random.default_rng(np.random.SeedSequence([seed, 100 + cam_index, k]))


def _render_camera_video(
    scenario_name: str, seed: int, cam_index: int, audio_samples: np.ndarray, out_path: str, progress: bool, position: int, max_frames: int | None = None
) -> dict:
    """Render and encode one camera's video (runs in a worker process).

    Rebuilds the deterministic world from (scenario, seed) rather than pickling it.

    Returns
    -------
    dict
        name, n_frames, render_s (wall), file_bytes, subframes, cached_frames, audio_check.
    """
    cv2.setNumThreads(1)
    t_start = time.perf_counter()
    world = build_world(scenario_name, seed)
    cam = world.cameras[cam_index]
    renderer = CameraRenderer(world.scene, cam, world.motion, world.scenario.render)
    # a bumped camera: the frames after the bump through a renderer of the new pose (its own static
    # background and face plans: the whole image moves), built when the first such frame comes
    renderer_after = None
    n_frames = cam.n_frames if max_frames is None else min(cam.n_frames, int(max_frames))
    if n_frames < cam.n_frames and audio_samples is not None:
        audio_samples = audio_samples[: int(round((float(cam.frame_start_tau_s(n_frames - 1)) + 1.0 / float(cam.fps) if n_frames < cam.n_frames else cam.record_end_tau_s()) * world.scenario.audio_rate_hz))]
    out_path = Path(out_path)
    luma = np.empty((cam.height_px, cam.width_px), np.uint8)
    with atomic_path(out_path, suffix=".mp4") as tmp:
        with CameraVideoWriter(tmp, cam.width_px, cam.height_px, cam.fps, audio_samples, world.scenario.audio_rate_hz,
                               world.scenario.x264_options, variable_frame_times=cam.frame_times_s is not None) as w:
            for k in tqdm(range(n_frames), desc=cam.name, position=position, disable=not progress, leave=True, mininterval=1.0):
                if cam.bump is not None and k >= cam.bump.first_frame:
                    if renderer_after is None:
                        renderer_after = CameraRenderer(world.scene, cam.pose_at_frame(k), world.motion, world.scenario.render)
                    rad = renderer_after.render_linear(k)
                else:
                    rad = renderer.render_linear(k)
                renderer.sensor(rad, frame_noise_rng(seed, cam_index, k), out=luma)
                w.write(luma, None if cam.frame_times_s is None else float(cam.frame_times_s[k]))
        check = None if audio_samples is None else audio_alignment_lag_samples(tmp, audio_samples)
        os.chmod(tmp, 0o644)
    wall = time.perf_counter() - t_start
    info = {
        "name": cam.name,
        "n_frames": n_frames,
        "render_s": wall,
        "file_bytes": out_path.stat().st_size,
        "subframes": renderer.stats["subframes"] + (renderer_after.stats["subframes"] if renderer_after else 0),
        "cached_frames": renderer.stats["cached"] + (renderer_after.stats["cached"] if renderer_after else 0),
        "audio_check": check,
    }
    log.info("%s: %d frames in %.1f s (%.1f ms/frame), %.1f MB", cam.name, n_frames, wall, 1e3 * wall / max(n_frames, 1), info["file_bytes"] / 1e6)
    return info


# --------------------------------------------------------------------------- campaign


def simulate_campaign(
    scenario: str, out_dir, seed: int = 0, progress: bool = True, workers: int | None = None, max_frames: int | None = None,
    with_audio: bool = True,
) -> Path:
    """Simulate a complete synthetic campaign folder (contract format + truth/).

    Parameters
    ----------
    scenario : str
        A name in :data:`SCENARIOS` ("demo", "smoke", "rolling"), or "calibration":
        calibration clips (shakecam.simulate.calibration; ``workers`` and ``max_frames`` unused).
    out_dir : str or Path
        The campaign folder to write (created; existing files are replaced).
    seed : int
        Seed of every random part; same (scenario, seed) -> same truth and frames.
    progress : bool
        Show a tqdm bar per camera.
    workers : int or None
        Processes rendering cameras in parallel (default min(2, cameras, CPUs));
        1 renders in this process.
    max_frames : int or None
        Preview / test mode: render only the first ``max_frames`` frames of each
        camera (the truth still covers the whole scenario). None: everything.
    with_audio : bool
        False: videos without an audio track and campaign.yaml ``sync.method: motion``
        (cameras that record no sound; the sync from the table motion alone). The lab sound
        and each camera's recording are still drawn, so every other byte stays the same.

    Returns
    -------
    Path
        ``out_dir``.
    """
    if scenario == "calibration":  # board clips for `shakecam calibrate` (issue 22): not a campaign
        from .calibration import simulate_calibration

        return simulate_calibration(out_dir, seed=seed, progress=progress)
    t0 = time.perf_counter()
    out = Path(out_dir)
    (out / "videos").mkdir(parents=True, exist_ok=True)
    world = build_world(scenario, seed)
    sc, cams, scene, motion = world.scenario, world.cameras, world.scene, world.motion

    # ---- audio: one lab sound, each camera's own recording
    t_first = min(c.offset_s for c in cams) - 0.05
    t_last = max(c.to_reference_s(c.record_end_tau_s()) for c in cams) + 0.05
    claps = (round(sc.rest_window_s[0] - 0.15, 3), round(0.5 * (sc.rest_window_s[1] + sc.excitation_start_s), 3))
    source = audio.lab_sound(t_first, t_last - t_first, float(sc.audio_rate_hz), world.base, seed, clap_times_s=claps)
    recordings, delays = {}, {}
    for i, c in enumerate(cams):
        delays[c.name] = audio.acoustic_delay_s(scene.source_mm, c.mic_mm)
        n_audio = int(round(c.record_end_tau_s() * sc.audio_rate_hz))
        recordings[c.name] = audio.record(
            source, c.offset_s, c.drift_ppm, delays[c.name], c.audio_gain, c.audio_noise_std, n_audio, float(sc.audio_rate_hz), seed * 1000 + 17 + i
        )

    # ---- videos (process pool over cameras, longest first)
    order = sorted(range(len(cams)), key=lambda i: -cams[i].n_frames)
    jobs = [
        (sc.name, seed, i, recordings[cams[i].name] if with_audio else None, str(out / "videos" / f"{cams[i].name}.mp4"), progress,
         pos, max_frames)
        for pos, i in enumerate(order)
    ]
    infos = map_processes(_render_camera_video, jobs, max_workers=workers or min(2, available_cores()))
    info_by_cam = {inf["name"]: inf for inf in infos}

    # ---- truth and reference files
    _write_truth(out, world, delays, info_by_cam, claps)
    _write_lvdt(out, world)
    _write_campaign_yaml(out, world, "audio" if with_audio else "motion")
    log.info(
        "simulated %s (seed %d) into %s in %.1f s: %s",
        sc.name, seed, out, time.perf_counter() - t0,
        ", ".join(f"{n}: {i['n_frames']} frames {i['render_s']:.1f} s {i['file_bytes'] / 1e6:.1f} MB" for n, i in info_by_cam.items()),
    )
    return out


def _write_campaign_yaml(out: Path, world: World, sync_method: str = "audio") -> None:
    sc, scene = world.scenario, world.scene
    doc = {
        "name": sc.campaign_name,
        "tag_family": sc.tag_family,
        "tag_size_mm": float(sc.tag_size_mm),
        "cameras": {
            c.name: {
                "video": f"videos/{c.name}.mp4",
                "intrinsics": c.nominal_intrinsics(),
                "exposure_s": round(float(c.exposure_s), 7),
                "rolling_shutter_readout_s": float(c.rolling_shutter_readout_s),
            }
            for c in world.cameras
        },
        "sync": {"reference": world.cameras[0].name, "method": sync_method},
        "rest_window_s": [float(x) for x in sc.rest_window_s],
        "reference_tags": {str(i): [round(float(v), 4) for v in t.centre_mm] for i, t in scene.reference_tags().items()},
        "tracked_tags": {str(i): {"label": t.label, "level": int(t.level)} for i, t in scene.tracked_tags().items()},
        "motion_plane": scene.motion_plane,
        "lvdt": "reference/lvdt.csv",
    }
    text = f"# synthetic campaign: shakecam simulator, scenario {sc.name!r}, seed {sc.seed}\n" + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120)
    with atomic_path(out / "campaign.yaml") as tmp:
        tmp.write_text(text)
        os.chmod(tmp, 0o644)


def _write_lvdt(out: Path, world: World) -> None:
    sc, motion = world.scenario, world.motion
    t_lo = min(c.offset_s for c in world.cameras)
    t_hi = max(c.to_reference_s(c.record_end_tau_s()) for c in world.cameras)
    t0_lvdt = max(0.0, t_lo - sc.lvdt_offset_s)  # LVDT clock starts at 0
    n = int(np.floor((t_hi - sc.lvdt_offset_s - t0_lvdt) * sc.lvdt_rate_hz)) + 1
    t_lvdt = t0_lvdt + np.arange(n) / sc.lvdt_rate_hz
    d = motion.displacement_mm(sc.lvdt_offset_s + t_lvdt)[:, 0]
    rng = np.random.default_rng(np.random.SeedSequence([sc.seed, 2]))
    d = d + sc.lvdt_noise_mm * rng.standard_normal(n)
    df = pd.DataFrame({"time_s": np.round(t_lvdt, 6), "displacement_mm": np.round(d, 4)})
    (out / "reference").mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "reference" / "lvdt.csv") as tmp:
        df.to_csv(tmp, index=False, float_format="%.6g")
        os.chmod(tmp, 0o644)


def _write_truth(out: Path, world: World, delays: dict, info_by_cam: dict, claps) -> None:
    sc, scene, motion, cams = world.scenario, world.scene, world.motion, world.cameras
    truth = out / "truth"
    # motion: every tag, 1 kHz, covering every camera's recording
    t_lo = np.floor(min(c.offset_s for c in cams) * 1000.0) / 1000.0
    t_hi = max(c.to_reference_s(c.record_end_tau_s()) for c in cams) + 0.01
    t = np.round(t_lo + np.arange(int(np.ceil((t_hi - t_lo) * 1000.0)) + 1) / 1000.0, 6)
    levels = motion.displacement_mm(t)  # (N, L)
    ids = np.array(sorted(scene.tags))
    lev = np.array([scene.tags[i].level for i in ids])
    n = len(t)
    df = pd.DataFrame(
        {
            "time_s": np.tile(t, len(ids)),
            "tag_id": np.repeat(ids, n).astype(np.int64),
            "x_mm": levels[:, lev].T.ravel(),
            "y_mm": np.zeros(n * len(ids)),
            "z_mm": np.zeros(n * len(ids)),
        }
    )
    write_parquet(df, truth / "motion.parquet")
    write_json({c.name: {"offset_s": float(c.offset_s), "drift_ppm": float(c.drift_ppm)} for c in cams}, truth / "sync.json")
    write_json({c.name: {"K": c.K, "dist": c.dist, "R": c.R, "t": c.t_mm} for c in cams}, truth / "cameras.json")
    modal = world.frame.modes().to_json_dict()
    modal["note"] = "shear-frame eigen-solution; mode_shapes[i][j]: mode i at level levels[j] relative to the base, max |entry| = 1"
    write_json(modal, truth / "modal.json")

    roof = scene.n_levels - 1
    peaks = {}
    for name, (a, b) in sc.blur_windows_s.items():
        peaks[name] = {f"level{l}": {"peak_mm": motion.peak(l, a, b)[0], "peak_speed_mm_s": motion.peak(l, a, b)[1]} for l in range(scene.n_levels)}
    render = sc.render
    scene_doc = {
        "generator": "shakecam.simulate",
        "scenario": sc.name,
        "description": sc.description,
        "seed": sc.seed,
        "tag_family": sc.tag_family,
        "tag_size_mm": sc.tag_size_mm,
        "tags": {
            str(i): {
                "role": tg.role, "level": tg.level, "label": tg.label, "centre_mm": tg.centre_mm, "eu": tg.eu_mm, "ev": tg.ev_mm,
                "normal": tg.normal, "face": tg.face,
            }
            for i, tg in scene.tags.items()
        },
        "cameras": {
            c.name: {
                "width": c.width_px, "height": c.height_px, "fps": float(c.fps), "fps_fraction": [c.fps.numerator, c.fps.denominator],
                "n_frames": c.n_frames, "exposure_s": c.exposure_s, "rolling_shutter_readout_s": c.rolling_shutter_readout_s,
                "position_mm": c.centre_mm, "mic_mm": c.mic_mm, "acoustic_delay_s": delays[c.name],
                "audio": {"rate_hz": sc.audio_rate_hz, "gain": c.audio_gain, "noise_std": c.audio_noise_std,
                          "check": None if info_by_cam[c.name]["audio_check"] is None else
                          {k: (round(v, 4) if isinstance(v, float) else v) for k, v in info_by_cam[c.name]["audio_check"].items()},
                          "in_video": info_by_cam[c.name]["audio_check"] is not None},
                "sensor": {"full_well_e": c.full_well_e, "read_noise_e": c.read_noise_e, "exposure_gain": c.exposure_gain},
                "intrinsics_error": c.intrinsics_error,
                **({} if c.frame_times_s is None else {"frame_start_tau_s": [float(t) for t in c.frame_times_s]}),
                # truth/cameras.json holds the pose before the bump; this one from first_frame on
                **({} if c.bump is None else {"bump": {
                    "time_s": c.bump.time_s, "first_frame": c.bump.first_frame, "shift_px": c.bump.shift_px,
                    "roll_deg": c.bump.roll_deg, "R": c.bump.R, "t": c.bump.t_mm,
                    "first_frame_time_s": float(c.to_reference_s(c.frame_start_tau_s(c.bump.first_frame)))}}),
            }
            for c in cams
        },
        "sound_source_mm": scene.source_mm,
        "claps_s": list(claps),
        "timeline_s": {
            "rest_window": list(sc.rest_window_s), "excitation_start": sc.excitation_start_s, "excitation_end": sc.excitation_end_s,
            "resonance_crossing": sc.resonance_s, "roof_peak": motion.time_of_peak_response(roof),
            "free_vibration_end": sc.free_vibration_end_s, "blur_windows": sc.blur_windows_s,
        },
        "blur_window_peaks": peaks,
        "excitation": sc.excitation_info,
        "impacts": [{"time_s": t, "level": lv, "delta_velocity_mm_s": dv} for t, lv, dv in sc.impacts],
        "structure": {
            "n_stories": world.frame.n_stories, "masses_kg": world.frame.masses_kg, "story_stiffness_n_per_m": world.frame.stiffnesses_n_per_m,
            "damping_ratio": world.frame.damping_ratio, "level_top_z_mm": [sc.geometry.level_top_z_mm(l) for l in range(scene.n_levels)],
            "story_height_mm": sc.geometry.story_height_mm,
        },
        "lvdt": {"offset_s": sc.lvdt_offset_s, "drift_ppm": 0.0, "fs_hz": sc.lvdt_rate_hz, "noise_mm": sc.lvdt_noise_mm,
                 "clock": "reference t = offset_s + time_s * (1 + drift_ppm * 1e-6)"},
        "motion_plane": scene.motion_plane,
        "image_formation": {
            "supersample": render.supersample, "max_subframe_step_px": render.max_subframe_step_px,
            "transfer": "BT.709 OETF on linear signal; limited-range luma Y' = 16 + 219 V (decoded 'gray' = 255 V); chroma neutral",
            "noise": "shot (full_well_e electrons at signal 1) + read noise, in linear light before the transfer curve",
            "x264": sc.x264_options,
        },
        "notes": "OpenCV pixel convention (centre of the top-left pixel = (0, 0)); pupil-apriltags reports +0.5 px. "
        "Displacement is along X only (shear frame); every tag moves with its level; reference tags move with the table.",
    }
    write_json(scene_doc, truth / "scene.json")
    for f in truth.iterdir():
        os.chmod(f, 0o644)
