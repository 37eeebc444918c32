"""The detect step: one camera's video -> stages/detect/<camera>.parquet (+ the video's facts)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd

from .. import clocks
from ..blas import one_blas_thread
from ..campaign import load_campaign
from ..errors import CampaignError
from ..io import write_json, write_parquet
from ..layout import ResultsLayout, write_timing
from ..params import section_params


@one_blas_thread()  # the step's bits must not depend on other threads or the core count (shakecam.blas)
def detect_step(campaign_dir, results_dir, camera: str, params: dict, progress: bool = True) -> Path:
    """Detect every expected tag on every frame of one camera -> stages/detect/<camera>.parquet.

    Time stamps are on the camera's own clock (``tau_s``, mid-exposure of the tag's rows);
    the sync step maps them onto the reference clock. The wall time goes to
    stages/timing/detect-<camera>.json, apart from the cached outputs.
    """
    from ..detect import DetectorConfig, detect_video
    from ..video import frame_start_times_s, frame_timing_facts, probe_video

    campaign = load_campaign(campaign_dir)
    if camera not in campaign.cameras:
        raise CampaignError(campaign.root / "campaign.yaml", f"cameras.{camera}", "no such camera")
    cam = campaign.cameras[camera]
    info = probe_video(cam.video)
    layout = ResultsLayout(results_dir)
    times, tick_s = frame_start_times_s(cam.video)
    if len(times) != info.n_frames:
        raise CampaignError(cam.video, "video stream", f"{len(times)} time stamps for {info.n_frames} frames")
    facts = frame_timing_facts(times, info.fps)
    # a constant frame rate's time stamps are k / fps rounded to the time base: k / fps is exact
    nominal = np.arange(info.n_frames) / float(info.fps_fraction)
    clock = info.fps if np.max(np.abs(times - nominal)) <= 0.5 * tick_s + 1e-9 else times
    if np.ndim(clock):
        write_parquet(pd.DataFrame({"frame": np.arange(info.n_frames), "start_s": times}), layout.frame_times(camera))
    else:
        layout.frame_times(camera).unlink(missing_ok=True)
    config = DetectorConfig.from_params(campaign.tag_family, section_params(params, "detect"))
    t0 = time.perf_counter()
    df = detect_video(cam.video, campaign.expected_ids, config, progress=progress, desc=f"detect {camera}")
    wall_s = time.perf_counter() - t0
    df["tau_s"] = clocks.exposure_mid_tau_s(df["frame"].to_numpy(), df["v"].to_numpy(), clock,
                                            cam.exposure_s, cam.rolling_shutter_readout_s, info.height)
    exposure_facts = {}
    if not cam.exposure_given:  # left out of campaign.yaml: the blur of the fastest tags (shakecam.exposure)
        from ..exposure import exposure_from_footage

        exposure_s, exposure_facts = exposure_from_footage(cam.video, df, info.fps)
        df["tau_s"] = clocks.exposure_mid_tau_s(df["frame"].to_numpy(), df["v"].to_numpy(), clock,
                                                exposure_s, cam.rolling_shutter_readout_s, info.height)
    write_json({"camera": camera, "fps": info.fps, "fps_fraction": str(info.fps_fraction),
                "n_frames": info.n_frames, "width": info.width, "height": info.height,
                "duration_s": info.duration_s, "frame_times": {"time_base_s": tick_s, **facts,
                                                               "from_time_stamps": bool(np.ndim(clock))},
                **exposure_facts}, layout.video_info(camera))
    write_timing(layout, f"detect-{camera}", wall_s, n_frames=info.n_frames,
                 frames_per_s=info.n_frames / max(wall_s, 1e-9), stats=df.attrs.get("detect_stats", {}))
    return write_parquet(df, layout.raw_detections(camera))
