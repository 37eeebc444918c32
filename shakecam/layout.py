"""One campaign's results folder: every artefact's path, and the readers steps share
(docs/architecture.md, "Results folder layout").

The bottom layer of the steps: it knows where each file lives and how to read it back,
nothing of how it is computed, so every step, the report, the lab flow and the benches
name a file in one place.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from .campaign import Campaign
from .errors import CampaignError
from .io import read_json, read_parquet


class ResultsLayout:
    """Where each step writes, under one campaign's results folder."""

    def __init__(self, results_dir: str | Path):
        self.root = Path(results_dir)
        self.stages_dir = self.root / "stages"
        self.detect_dir = self.stages_dir / "detect"
        self.restore_dir = self.stages_dir / "restore"
        self.measure_dir = self.stages_dir / "measure"
        self.smooth_dir = self.stages_dir / "smooth"
        self.sysid_dir = self.stages_dir / "sysid"
        # wall times and hosts vary from run to run: apart from the cached outputs, so that a
        # rerun with identical results changes no output DVC hashes
        self.timing_dir = self.stages_dir / "timing"
        self.sync = self.root / "sync.json"
        self.poses = self.root / "poses.json"
        self.detections_dir = self.root / "detections"
        self.ablation = self.restore_dir / "ablation.parquet"
        self.restore_summary = self.restore_dir / "summary.json"
        # measure writes the measured rows here; smooth adds smoothed/filled rows -> displacement
        self.measured = self.measure_dir / "displacement.parquet"
        self.displacement = self.root / "displacement.parquet"
        self.smooth_summary = self.smooth_dir / "summary.json"
        self.stabilisation = self.sysid_dir / "stabilisation.json"
        self.sysid_input = self.sysid_dir / "input.json"
        self.modal = self.root / "modal.json"
        self.metrics = self.root / "metrics.json"
        self.report = self.root / "report.html"

    def raw_detections(self, camera: str) -> Path:
        """stages/detect/<camera>.parquet: detections on the camera's own clock."""
        return self.detect_dir / f"{camera}.parquet"

    def video_info(self, camera: str) -> Path:
        """stages/detect/<camera>.json: the video's facts (fps, frames, size)."""
        return self.detect_dir / f"{camera}.json"

    def frame_times(self, camera: str) -> Path:
        """stages/detect/<camera>.frames.parquet: each frame's start on the camera's clock, written
        only where the file's time stamps are not k / fps (a variable frame rate, dropped frames)."""
        return self.detect_dir / f"{camera}.frames.parquet"

    def restored_detections(self, camera: str) -> Path:
        return self.restore_dir / f"{camera}.parquet"

    def detections(self, camera: str) -> Path:
        """detections/<camera>.parquet (contract): raw + restored, time on the reference clock."""
        return self.detections_dir / f"{camera}.parquet"

    def timing(self, name: str) -> Path:
        """stages/timing/<name>.json: how long a step (or one camera's detection) took."""
        return self.timing_dir / f"{name}.json"

    @property
    def restore_times(self) -> Path:
        """stages/timing/restore-methods.json: the restore methods' ms per crop / frame, per camera and in
        the ablation (apart from stages/restore/: a time differs between identical runs)."""
        return self.timing("restore-methods")

    def relative(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()


def write_timing(layout: ResultsLayout, name: str, wall_s: float, **extra) -> Path:
    """stages/timing/<name>.json: a step's wall time and the process's peak resident memory so far
    (one process per step under dvc repro; the whole run's peak under `shakecam run`)."""
    import resource

    from .io import write_json

    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB
    return write_json({"wall_s": float(wall_s), "process_peak_rss_mb": round(peak_mb, 1), **extra},
                      layout.timing(name))


# ------------------------------------------------------------------------------------- readers
def read_raw_detections(campaign: Campaign, layout: ResultsLayout) -> tuple[dict[str, pd.DataFrame], dict[str, dict]]:
    """Every camera's raw detections and video facts (the detect step's files)."""
    dets, infos = {}, {}
    for name in campaign.cameras:
        p = layout.raw_detections(name)
        if not p.is_file():
            raise CampaignError(p, None, f"detections of camera {name} not found: run the detect step first")
        dets[name] = read_parquet(p)
        infos[name] = read_video_info(layout, name)
    return dets, infos


def read_video_info(layout: ResultsLayout, camera: str) -> dict:
    """One camera's video facts (stages/detect/<camera>.json), with ``frame_start_s`` (N,) where
    the detect step found the frames' time stamps off k / fps (shakecam.clocks.frame_clock)."""
    path = layout.video_info(camera)
    if not path.is_file():
        raise CampaignError(path, None, f"video info of camera {camera} not found: run the detect step first")
    info = read_json(path)
    times = layout.frame_times(camera)
    if times.is_file():
        info["frame_start_s"] = read_parquet(times)["start_s"].to_numpy(float)
    return info


def read_displacement(layout: ResultsLayout) -> tuple[pd.DataFrame, Path]:
    """The displacement table: displacement.parquet (after smoothing), else the measured rows of
    stages/measure/ (a step run before smoothing); and the file it came from."""
    for path in (layout.displacement, layout.measured):
        if path.is_file():
            return read_parquet(path), path
    raise CampaignError(layout.root, "displacement.parquet",
                        "no displacement table (displacement.parquet or stages/measure/): run the measure step first")


def read_poses(layout: ResultsLayout) -> dict:
    """poses.json -> {camera: CameraModel}."""
    from .geometry import CameraModel

    return {name: CameraModel.from_json_dict(d) for name, d in read_json(layout.poses).items()}
