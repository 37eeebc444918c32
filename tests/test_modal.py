"""The sysid step on an analytic 3-storey frame: free vibration after the table stops."""

from __future__ import annotations

import numpy as np
import pytest

from synth_results import JOLT_S, make_results


def _run(tmp, **kw):
    from shakecam.io import read_json
    from shakecam.modal import modal_truth_metrics
    from shakecam.steps.sysid import sysid_step
    from shakecam.params import load_params

    campaign, results = make_results(tmp, metrics=False, **kw)
    params = load_params(None)
    path = sysid_step(campaign, results, params)
    return read_json(path), read_json(results / "stages" / "sysid" / "input.json"), \
        modal_truth_metrics(campaign, results), results


@pytest.mark.parametrize("fused", [False, True], ids=["measured-all-interpolated", "fused-smoothed-filled"])
def test_sysid_step_free_vibration_matches_truth(tmp_path, fused):
    modal, inp, cmp, results = _run(tmp_path, fused=fused)
    assert set(modal) == {"fdd", "sobi", "ssi"}
    for m, r in modal.items():
        assert r["levels"] == [1, 2, 3] and len(r["frequencies_hz"]) == 3
        assert np.max(np.abs(r["mode_shapes"]), axis=1) == pytest.approx(1.0)
    # the free vibration: from just after the table's last jolt to the end
    t0, t1 = modal["ssi"]["segment_s"]
    assert inp["segment"]["mode"] == "free" and JOLT_S < t0 < JOLT_S + 0.4 and t1 > 14.9
    assert inp["relative_to_base"] and inp["view"] == ("fused" if fused else "all")
    # gaps are never silent: the filled share is reported
    ff = modal["ssi"]["filled_fraction"]
    assert (0.05 < ff < 0.3) if fused else (0 < ff < 0.05)
    for m in ("fdd", "ssi"):
        err = np.abs(cmp[m]["frequency_error_pct"])
        assert np.all(err < 1.0), (m, err)
        mac = np.asarray(cmp[m]["mac"])
        assert np.all(mac[:2] >= 0.95), (m, mac)
    # mode 3 (22.3 Hz, 2.5 % damping) decays within ~0.3 s; its shape is the hard part:
    # SSI's stays >= 0.95 on the measured record, FDD's first singular vector is pulled by mode 2
    if not fused:
        assert cmp["ssi"]["mac"][2] >= 0.95
    assert cmp["fdd"]["mac"][2] >= 0.8
    assert cmp["sobi"]["frequency_error_pct"][0] is not None  # SOBI reported
    stab = (results / "stages" / "sysid" / "stabilisation.json")
    assert stab.is_file()


def test_sysid_segment_options_and_errors(tmp_path):
    from shakecam.errors import CampaignError
    from shakecam.io import read_json
    from shakecam.steps.sysid import sysid_step
    from shakecam.params import merge_params

    campaign, results = make_results(tmp_path, fused=False, metrics=False)
    p = sysid_step(campaign, results, merge_params({"sysid": {"segment": [10.0, 14.0], "methods": ["ssi"]}}))
    modal = read_json(p)
    assert list(modal) == ["ssi"]
    assert modal["ssi"]["segment_s"][0] >= 10.0 and modal["ssi"]["segment_s"][1] <= 14.0
    modal = read_json(sysid_step(campaign, results, merge_params({"sysid": {"segment": "all", "methods": ["fdd"]}})))
    assert modal["fdd"]["segment_s"][0] < 0.1
    with pytest.raises(CampaignError, match="sysid.segment"):
        sysid_step(campaign, results, merge_params({"sysid": {"segment": "quiet"}}))
    with pytest.raises(CampaignError, match="sysid.methods"):
        sysid_step(campaign, results, merge_params({"sysid": {"methods": ["fft"]}}))
