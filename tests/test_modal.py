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
    # every mode carries its verdict and a frequency std (docs/campaign-format.md, modal.json)
    for m, r in modal.items():
        assert len(r["identified"]) == len(r["reason"]) == len(r["frequency_std_hz"]) == 3
        assert all((why is None) == ok for ok, why in zip(r["identified"], r["reason"]))
        assert r["noise_floor"]["source"] == ("smoother std" if fused else "rest window")
    for m in ("fdd", "ssi"):
        # modes 1-2 ring far above the noise in both records: identified, within 1 %
        assert cmp[m]["identified"][:2] == [True, True], (m, cmp[m])
        # only identified modes are compared, and every one of them is right
        err = np.abs([e for e in cmp[m]["frequency_error_pct"] if e is not None])
        assert np.all(err < 1.0), (m, err)
        mac = np.asarray(cmp[m]["mac"][:2])
        assert np.all(mac >= 0.95), (m, mac)
    # mode 3 (22.3 Hz, 2.5 % damping) decays within ~0.3 s. On the measured record it stands
    # 6x above the floor: identified, SSI's shape >= 0.95, FDD's (pulled by mode 2) >= 0.8. The
    # fused record fills 13 % of its samples with 0.3 mm noise (the synthetic smoother's band):
    # its floor is 10x higher and mode 3's peak (1.7x the floor) is not a result there.
    if not fused:
        assert cmp["ssi"]["identified"][2] and cmp["fdd"]["identified"][2]
        assert cmp["ssi"]["mac"][2] >= 0.95
        assert cmp["fdd"]["mac"][2] >= 0.8
    else:
        for m in ("fdd", "sobi", "ssi"):
            assert modal[m]["identified"][2] is False and "below the noise floor" in modal[m]["reason"][2]
            assert cmp[m]["frequency_error_pct"][2] is None and cmp[m]["not_identified"][0]["mode"] == 3
    # SOBI (blind source separation) on the same records: modes 1-2 identified, measured at
    # -0.04 / +0.05 % (MAC 0.9999 / 0.999) measured, -0.010 / -0.008 % fused
    assert cmp["sobi"]["identified"][:2] == [True, True], cmp["sobi"]
    assert np.all(np.abs(cmp["sobi"]["frequency_error_pct"][:2]) < 0.1), cmp["sobi"]
    assert np.all(np.asarray(cmp["sobi"]["mac"][:2]) >= 0.995), cmp["sobi"]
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


def test_modal_summary_names_the_modes_not_identified(tmp_path):
    from shakecam.modal import load_modal_results, modal_summary

    modal = {"ssi": {"frequencies_hz": [5.5, 11.1, 26.1], "damping_ratios": [0.02, 0.05, None],
                     "mode_shapes": [[0.4, 0.8, 1.0], [1.0, 0.1, -0.5], [0.3, -1.0, 0.2]], "levels": [1, 2, 3],
                     "identified": [True, False, False], "reason": [None, "unstable", "below the noise floor"],
                     "frequency_std_hz": [0.001, 0.2, None]},
             "fdd": {"frequencies_hz": [], "damping_ratios": [], "mode_shapes": [], "levels": [1, 2, 3],
                     "error": "record too short"}}
    s = modal_summary(modal)
    assert s["ssi"]["frequencies_hz"] == [5.5] and s["ssi"]["frequency_std_hz"] == [0.001]
    assert [d["mode"] for d in s["ssi"]["not_identified"]] == [2, 3]
    assert s["ssi"]["not_identified"][1] == {"mode": 3, "frequency_hz": 26.1, "reason": "below the noise floor"}
    assert s["fdd"]["error"] == "record too short"
    r = load_modal_results(modal)["ssi"]
    assert r.identified.tolist() == [True, False, False] and r.reasons[1] == "unstable"
    assert np.isnan(r.frequency_std_hz[2])
