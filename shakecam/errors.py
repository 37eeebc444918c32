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


class StepError(RuntimeError):
    """A pipeline step failed on something that is not bad input (a bug, a lost file, memory):
    names the step, so the one line a user sees says where; the cause is chained (``-v``)."""

    def __init__(self, step: str, cause: BaseException):
        self.step = step
        text = str(cause).strip().splitlines()
        super().__init__(f"step {step} failed: {type(cause).__name__}: {text[0] if text else ''}".rstrip(": "))
