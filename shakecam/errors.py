"""Errors a lab user sees: one line naming the file and the field."""

from __future__ import annotations

from pathlib import Path


class CampaignError(ValueError):
    """Bad input: names the file and the field (e.g. ``campaign.yaml: cameras.cam1.intrinsics.fx: not a number``)."""

    def __init__(self, file: str | Path, field: str | None, problem: str):
        self.file = str(file)
        self.field = field
        self.problem = problem
        where = f"{self.file}: {field}" if field else self.file
        super().__init__(f"{where}: {problem}")


class VideoError(CampaignError):
    """A video file that cannot be opened, decoded or lacks a required stream."""
