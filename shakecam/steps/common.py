"""What every step after sync loads the same way."""

from __future__ import annotations

from ..campaign import Campaign, load_campaign
from ..layout import ResultsLayout
from ..survey import campaign_as_surveyed


def load_campaign_as_measured(campaign_dir, layout: ResultsLayout) -> Campaign:
    """The campaign, with reference tags listed without coordinates (and a motion plane left
    out) completed by what the sync step surveyed (poses.json; shakecam/survey.py)."""
    return campaign_as_surveyed(load_campaign(campaign_dir), layout.poses)
