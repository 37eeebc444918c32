"""Named simulator scenarios: everything a synthetic campaign is made from.

- ``demo``: the paper's shake-table test (section 4): three-story aluminium
  frame (230 mm stories, 0.66 kg plates, f1 = 5.5 Hz), a 15 s velocity-limited
  +-10 mm up-chirp through the first resonance and 5 s of free vibration,
  three 1920x1080 cameras at 59.94 fps with a 1/165 s shutter and f = 16 mm
  (fx ~ 1300 px), tag25h9. The tag size is chosen so that raw detection fails
  on the upper floors near resonance as in the paper's Fig. 10 / Table 2.
- ``smoke``: a tiny, fast campaign for tests: two stories, two 640x360
  cameras at 30 fps, ~4.3 s, a short chirp through resonance.
- ``rolling``: like ``smoke``, with a rolling shutter and lens distortion on
  the second camera.
- ``vfr``: like ``smoke``, the second camera a phone's clock (variable frame rate, dropped frames).
- ``blur``: like ``smoke``, a 1/30 s exposure: the roof's tags are missed near resonance, so a
  short run exercises restoration (tests/test_end_to_end.py).
- ``bump``: like ``smoke``, 8 s with 6 s of band-limited random table motion (stationary, so the
  errors before and after compare), and cam2 knocked at mid-record (4.0 s): its image shifts by
  2 px and turns by 0.1 deg (docs/measurement.md, "A camera that moves").

A scenario is a :class:`Scenario` built by ``SCENARIOS[name](seed)``; the seed
sets the random parts (textures, intrinsics errors, sensor and audio noise, the
lab's sound), never the design.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from fractions import Fraction
from typing import Callable


from . import structure
from .render import RenderSettings
from .scene import FrameGeometry
from .writer import X264_OPTIONS

__all__ = ["CameraParams", "Scenario", "SCENARIOS", "get_scenario"]


@dataclass
class CameraParams:
    """Design of one camera (the true values; the seed adds calibration errors).

    Attributes
    ----------
    name : str
    width_px, height_px : int
    fps : Fraction
    f_px : float
        Focal length (px), fx = fy.
    azimuth_deg, elevation_deg, distance_mm, roll_deg : float
        Pose on a sphere around ``target_mm`` (see ``scene.camera_from_orbit``).
    target_mm : tuple
        (3,) point the optical axis goes through.
    principal_offset_px : tuple
        (2,) principal point minus the image centre ((W-1)/2, (H-1)/2) (px).
    dist : tuple
        (5,) k1, k2, p1, p2, k3.
    exposure_s, rolling_shutter_readout_s : float
    offset_s, drift_ppm : float
        Clock relative to the reference camera.
    full_well_e, read_noise_e, exposure_gain : float
        Sensor (see ``scene.CameraSpec``).
    audio_gain, audio_noise_std : float
    frame_jitter_s : float
        A variable frame rate (phones): each frame's exposure starts up to this far (uniform)
        from its nominal ``k / fps``; 0: a constant frame rate.
    dropped_frames : tuple of int
        Nominal frames the camera never writes (the file's time stamps skip them).
    bump_time_s : float or None
        The camera is knocked at this reference time (s): from the first frame exposed after it on
        it is turned about its own centre by ``bump_shift_px`` and ``bump_roll_deg``
        (``scene.CameraBump``); None: it stays put.
    bump_shift_px : tuple
        (2,) how far the bump moves the image at the principal point (px): pan and tilt.
    bump_roll_deg : float
        The bump's rotation about the optical axis (deg).
    """

    name: str
    width_px: int
    height_px: int
    fps: Fraction
    f_px: float
    azimuth_deg: float
    elevation_deg: float
    distance_mm: float
    roll_deg: float = 0.0
    target_mm: tuple = (0.0, -80.0, 330.0)
    principal_offset_px: tuple = (0.0, 0.0)
    dist: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    exposure_s: float = 1.0 / 165.0
    rolling_shutter_readout_s: float = 0.0
    offset_s: float = 0.0
    drift_ppm: float = 0.0
    full_well_e: float = 3500.0
    read_noise_e: float = 5.0
    exposure_gain: float = 0.85
    audio_gain: float = 0.8
    audio_noise_std: float = 0.002
    frame_jitter_s: float = 0.0
    dropped_frames: tuple = ()
    bump_time_s: float | None = None
    bump_shift_px: tuple = (0.0, 0.0)
    bump_roll_deg: float = 0.0


@dataclass
class Scenario:
    """Everything one synthetic campaign is made from.

    Times are on the reference clock (camera ``cameras[0]``), seconds.

    Attributes
    ----------
    name, campaign_name, description : str
    seed : int
    frame : Callable[[], structure.ShearFrame]
    excitation : Callable[[], structure.BaseMotion]
        Base motion on a grid starting at t = 0 (at rest before ``excitation_start_s``).
    excitation_info : dict
        Parameters of the excitation, for truth/scene.json.
    excitation_start_s, excitation_end_s, free_vibration_end_s : float
    resonance_s : float
        When the chirp's instantaneous frequency passes the first natural frequency.
    blur_windows_s : dict
        ``{"mild": [a, b], "medium": ..., "severe": ...}``.
    rest_window_s : tuple
    record_end_s : float
        Every camera records until at least this reference time.
    geometry : FrameGeometry
    tag_family : str
    tag_size_mm : float
    cameras : list[CameraParams]
    source_mm : tuple
        (3,) sound source (the actuator).
    lvdt_offset_s, lvdt_rate_hz, lvdt_noise_mm : float
        LVDT clock (reference t = offset + lvdt time), rate and noise.
    audio_rate_hz : int
    render : RenderSettings
    x264_options : dict
    intrinsics_error : dict
        Spread of the campaign.yaml intrinsics errors: ``fx_rel``, ``cx_px``.
    impacts : list of (t_s, level, delta_velocity_mm_s)
        Hammer taps on the frame (an impact test): they excite the higher modes in the
        free vibration, which a chirp ending near f1 leaves almost at rest.
    """

    name: str
    campaign_name: str
    description: str
    seed: int
    frame: Callable
    excitation: Callable
    excitation_info: dict
    excitation_start_s: float
    excitation_end_s: float
    free_vibration_end_s: float
    resonance_s: float
    blur_windows_s: dict
    rest_window_s: tuple
    record_end_s: float
    geometry: FrameGeometry
    tag_family: str
    tag_size_mm: float
    cameras: list
    source_mm: tuple = (400.0, 0.0, -90.0)
    lvdt_offset_s: float = -0.37
    lvdt_rate_hz: float = 1000.0
    lvdt_noise_mm: float = 0.01
    audio_rate_hz: int = 48000
    render: RenderSettings = field(default_factory=RenderSettings)
    x264_options: dict = field(default_factory=lambda: dict(X264_OPTIONS))
    intrinsics_error: dict = field(default_factory=lambda: {"fx_rel": 0.003, "cx_px": 2.0})
    impacts: list = field(default_factory=list)


FPS_5994 = Fraction(60000, 1001)


def demo(seed: int = 0) -> Scenario:
    """The paper's experiment (section 4), see the module docstring.

    Timeline (reference clock = cam1): rest 0-2 s (rest window 0.3-1.5 s),
    up-chirp 2-17 s (0.5 -> 6.06 Hz, passes f1 = 5.5 Hz at 15.5 s, the roof
    peaks at ~16.6 s with ~60 mm / ~2.1 m/s), free vibration 17-22 s. Blur
    windows: the paper's 12-13 / 13-14 / 14-15 s after the excitation start,
    i.e. the three seconds before the response peak. cam2 and cam3 started
    2.54 s and 2.59 s before cam1 (the paper's audio shifts) and drift +35 and
    -48 ppm; cam3 has mild barrel distortion.
    """
    f1_hz, start_s, dur_s, tail_s, res_at_s = 5.5, 2.0, 15.0, 5.0, 13.5
    f_end = 0.5 + (f1_hz - 0.5) * dur_s / res_at_s
    W, H, f_px = 1920, 1080, 1300.0
    common = dict(width_px=W, height_px=H, fps=FPS_5994, f_px=f_px, exposure_s=1.0 / 165.0, target_mm=(0.0, -60.0, 345.0))
    cams = [
        CameraParams("cam1", azimuth_deg=-8.0, elevation_deg=19.0, distance_mm=1150.0, roll_deg=0.6, principal_offset_px=(6.5, -4.0), **common),
        CameraParams(
            "cam2", azimuth_deg=-28.0, elevation_deg=23.0, distance_mm=1160.0, roll_deg=-0.8, principal_offset_px=(-9.0, 5.5),
            offset_s=-2.54, drift_ppm=35.0, audio_gain=0.7, **common,
        ),
        CameraParams(
            "cam3", azimuth_deg=27.0, elevation_deg=22.0, distance_mm=1160.0, roll_deg=1.1, principal_offset_px=(4.0, 8.0),
            dist=(-0.06, 0.035, 0.0004, -0.0003, 0.0), offset_s=-2.59, drift_ppm=-48.0, audio_gain=0.9, **common,
        ),
    ]
    return Scenario(
        name="demo",
        campaign_name=f"alu3f-chirp-demo-s{seed}",
        description="paper section 4: three-story aluminium frame, 15 s velocity-limited up-chirp through f1, 3 cameras",
        seed=seed,
        frame=lambda: structure.aluminium_three_story(f1_hz=f1_hz, damping_ratio=0.02),
        excitation=lambda: structure.demo_excitation(f1_hz=f1_hz, start_s=start_s, duration_s=dur_s, tail_s=tail_s, resonance_at_s=res_at_s),
        excitation_info={
            "kind": "upchirp", "f_start_hz": 0.5, "f_end_hz": f_end, "duration_s": dur_s, "amplitude_mm": 10.0,
            "max_velocity_mm_s": 100.0, "taper_s": 0.5, "start_s": start_s, "f1_design_hz": f1_hz,
        },
        excitation_start_s=start_s,
        excitation_end_s=start_s + dur_s,
        free_vibration_end_s=start_s + dur_s + tail_s,
        resonance_s=start_s + res_at_s,
        blur_windows_s={"mild": [start_s + 12.0, start_s + 13.0], "medium": [start_s + 13.0, start_s + 14.0], "severe": [start_s + 14.0, start_s + 15.0]},
        rest_window_s=(0.3, 1.5),
        record_end_s=start_s + dur_s + tail_s,
        geometry=FrameGeometry(n_stories=3),
        tag_family="tag25h9",
        tag_size_mm=26.0,
        cameras=cams,
        # the operator taps floor 1 as the table stops (0.6 m/s on ~1 kg): modes 2 and 3 ring
        impacts=[(start_s + dur_s + 0.25, 1, 600.0)],
    )


def _small(seed: int, name: str, rolling: bool, cam2_timing: dict | None = None, exposure_s: float = 1.0 / 120.0) -> Scenario:
    f1_hz, start_s, dur_s, tail_s = 4.0, 1.0, 2.4, 0.9
    W, H, f_px = 640, 360, 600.0
    common = dict(width_px=W, height_px=H, fps=Fraction(30), f_px=f_px, exposure_s=exposure_s, target_mm=(0.0, -80.0, 240.0))
    cam2_extra = {}
    if rolling:
        cam2_extra = dict(rolling_shutter_readout_s=0.024, dist=(-0.08, 0.05, 0.0005, -0.0004, 0.0))
    cam2_extra.update(cam2_timing or {})
    cams = [
        CameraParams("cam1", azimuth_deg=-10.0, elevation_deg=20.0, distance_mm=1250.0, roll_deg=0.5, principal_offset_px=(2.5, -1.5), **common),
        CameraParams(
            "cam2", azimuth_deg=24.0, elevation_deg=24.0, distance_mm=1300.0, roll_deg=-0.7, principal_offset_px=(-2.0, 2.5),
            offset_s=0.35, drift_ppm=30.0, audio_gain=0.7, **common, **cam2_extra,
        ),
    ]
    f_start, f_end = 1.0, 4.6
    return Scenario(
        name=name,
        campaign_name=f"synth-{name}-s{seed}",
        description=f"{name}: two stories, short chirp through f1, two 640x360 cameras" + (" (cam2 rolling shutter + distortion)" if rolling else ""),
        seed=seed,
        frame=lambda: structure.uniform_frame(2, structure.PLATE_MASS_KG + structure.FLOOR_SELF_MASS_KG, f1_hz, 0.02),
        excitation=lambda: structure.upchirp(
            dur_s, f_start, f_end, 8.0, max_velocity_mm_s=120.0, start_s=start_s, end_s=start_s + dur_s + tail_s, taper_s=0.3
        ),
        excitation_info={
            "kind": "upchirp", "f_start_hz": f_start, "f_end_hz": f_end, "duration_s": dur_s, "amplitude_mm": 8.0,
            "max_velocity_mm_s": 120.0, "taper_s": 0.3, "start_s": start_s, "f1_design_hz": f1_hz,
        },
        excitation_start_s=start_s,
        excitation_end_s=start_s + dur_s,
        free_vibration_end_s=start_s + dur_s + tail_s,
        resonance_s=start_s + (f1_hz - f_start) / (f_end - f_start) * dur_s,
        blur_windows_s={},
        rest_window_s=(0.4, 0.9),
        record_end_s=start_s + dur_s + tail_s,
        geometry=FrameGeometry(n_stories=2, table_half_mm=330.0, base_height_mm=80.0, tag_x_mm=52.0),
        tag_family="tag25h9",
        tag_size_mm=45.0,
        cameras=cams,
        lvdt_offset_s=-0.2,
        render=RenderSettings(supersample=3, background_supersample=2),
    )


def smoke(seed: int = 0) -> Scenario:
    """Tiny and fast (tests): 2 stories, 2 cameras 640x360 at 30 fps, ~4.3 s."""
    return _small(seed, "smoke", rolling=False)


def rolling(seed: int = 0) -> Scenario:
    """Like :func:`smoke`, with a rolling shutter (24 ms) and lens distortion on cam2."""
    return _small(seed, "rolling", rolling=True)


def vfr(seed: int = 0) -> Scenario:
    """Like :func:`smoke`, with cam2 a phone's clock: a variable frame rate (each frame up to 4 ms
    from k / fps) and 3 dropped frames, two of them during the chirp."""
    sc = _small(seed, "vfr", rolling=False, cam2_timing=dict(frame_jitter_s=0.004, dropped_frames=(20, 61, 62)))
    sc.description += " (cam2 variable frame rate, 3 dropped frames)"
    return sc


def blur(seed: int = 0) -> Scenario:
    """Like :func:`smoke`, with a 1/30 s exposure (the whole frame period): the roof's tags smear
    near resonance and some are missed, so a short run restores (tests)."""
    sc = _small(seed, "blur", rolling=False, exposure_s=1.0 / 30.0)
    sc.description += " (1/30 s exposure: blur misses near resonance)"
    return sc


def rolling_long(seed: int = 0) -> Scenario:
    """Like :func:`rolling`, with a test's length of motion: 1 s at rest, a 15 s up-chirp through f1
    (1 -> 4.6 Hz), 2 s of free vibration. A drift from the table motion alone needs such a record
    (the 2.4 s chirp of :func:`rolling` pins it only to +-70 ppm; docs/sync.md)."""
    start_s, dur_s, tail_s, f_start, f_end = 1.0, 15.0, 2.0, 1.0, 4.6
    sc = _small(seed, "rolling-long", rolling=True)
    sc.excitation = lambda: structure.upchirp(dur_s, f_start, f_end, 8.0, max_velocity_mm_s=120.0, start_s=start_s,
                                              end_s=start_s + dur_s + tail_s, taper_s=0.3)
    sc.excitation_info.update(duration_s=dur_s)
    sc.excitation_start_s, sc.excitation_end_s = start_s, start_s + dur_s
    sc.free_vibration_end_s = sc.record_end_s = start_s + dur_s + tail_s
    sc.resonance_s = start_s + (4.0 - f_start) / (f_end - f_start) * dur_s
    sc.description = (f"rolling-long: two stories, {dur_s:g} s chirp through f1, two 640x360 cameras "
                      "(cam2 rolling shutter + distortion)")
    return sc


#: the bump scenario's knock: how far cam2's image moves (px, 2 px in all: a pan and a tilt) and
#: turns (deg), and when (reference clock, s: mid-record)
BUMP_SHIFT_PX = (1.6, -1.2)
BUMP_ROLL_DEG = 0.1
BUMP_TIME_S = 4.0


def bump(seed: int = 0) -> Scenario:
    """Like :func:`smoke`, 8 s long: 1 s at rest, 6 s of band-limited random table motion (1.5-6 Hz,
    2.5 mm rms, through f1 = 4 Hz: the roof's response is stationary, so its errors before and after
    the knock compare), 1 s of the table still; cam2 knocked at :data:`BUMP_TIME_S` (mid-record,
    during the motion) by :data:`BUMP_SHIFT_PX` and :data:`BUMP_ROLL_DEG`, a turn about its centre."""
    start_s, dur_s, tail_s = 1.0, 6.0, 1.0
    sc = _small(seed, "bump", rolling=False, cam2_timing=dict(bump_time_s=BUMP_TIME_S, bump_shift_px=BUMP_SHIFT_PX,
                                                              bump_roll_deg=BUMP_ROLL_DEG))
    band, rms_mm, vmax = (1.5, 6.0), 2.5, 120.0
    sc.excitation = lambda: structure.band_limited_random(dur_s, band[0], band[1], rms_mm, seed=seed, start_s=start_s,
                                                          end_s=start_s + dur_s + tail_s, taper_s=0.3,
                                                          max_velocity_mm_s=vmax)
    sc.excitation_info = {"kind": "band_limited_random", "f_low_hz": band[0], "f_high_hz": band[1], "rms_mm": rms_mm,
                          "max_velocity_mm_s": vmax, "taper_s": 0.3, "duration_s": dur_s, "start_s": start_s,
                          "f1_design_hz": 4.0}
    sc.excitation_start_s, sc.excitation_end_s = start_s, start_s + dur_s
    sc.free_vibration_end_s = sc.record_end_s = start_s + dur_s + tail_s
    sc.resonance_s = start_s + 0.5 * dur_s  # no sweep: the whole motion excites f1
    sc.description = (f"bump: two stories, {dur_s:g} s of band-limited random motion, two 640x360 cameras, cam2 "
                      f"knocked at {BUMP_TIME_S:g} s ({BUMP_SHIFT_PX} px, {BUMP_ROLL_DEG:g} deg)")
    return sc


#: name -> factory(seed) -> Scenario
SCENARIOS: dict[str, Callable[[int], Scenario]] = {"demo": demo, "smoke": smoke, "rolling": rolling, "vfr": vfr,
                                                   "blur": blur, "bump": bump, "rolling-long": rolling_long}


def get_scenario(name: str, seed: int = 0) -> Scenario:
    """The scenario called ``name`` for ``seed``; ValueError naming the known ones otherwise."""
    try:
        return SCENARIOS[name](seed)
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(sorted(SCENARIOS))}") from None
