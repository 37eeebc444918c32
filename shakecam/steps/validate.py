"""Validation of a campaign's inputs before any step runs (the CLI's and the flows' first call)."""

from __future__ import annotations

from pathlib import Path

from ..campaign import Campaign, check_intrinsics_fit_video, load_campaign
from ..errors import CampaignError


def validate_inputs(campaign_dir: str | Path) -> Campaign:
    """Validate campaign.yaml and every video (streams present, audio when sync.method is audio)."""
    from ..video import probe_video

    campaign = load_campaign(campaign_dir)
    for name, cam in campaign.cameras.items():
        info = probe_video(cam.video)
        if info.n_frames < 2:
            raise CampaignError(cam.video, "video", f"only {info.n_frames} frames")
        if campaign.sync_method == "audio" and not info.has_audio:
            raise CampaignError(cam.video, "audio", f"camera {name} has no audio track but sync.method is audio: "
                                                    "write sync.method: auto (audio where there is some, the table "
                                                    "motion elsewhere) or motion")
        check_intrinsics_fit_video(campaign, name, info.width, info.height)  # size, cx / cy inside the frame
    return campaign
