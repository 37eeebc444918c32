"""Pipeline parameters: defaults, and merging with a params.yaml.

params.yaml has one section per pipeline step (detect, sync, restore, measure, smooth, sysid,
metrics), each a frozen dataclass below; a section may hold only the keys that differ from the
defaults. Unknown keys are an error (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import yaml

from .errors import CampaignError

# ------------------------------------------------------------------------------ typed sections
# A section's parameters as one frozen dataclass: the one home of each parameter's default, type
# and allowed values, built and checked once when the parameters are loaded (a wrong type or value
# is a CampaignError naming the section and key). Steps read attributes; nothing falls back to a
# default of its own.

@dataclass(frozen=True)
class DetectParams:
    """params.yaml ``detect``: AprilTag detection and tracking (docs/detection.md).

    The detector's and the tracker's internal settings (decimations, rescans, crops, the
    false-positive filters but the margin) are the defaults of shakecam.detect.DetectorConfig,
    each with why its value; DetectorConfig takes these two defaults from here.
    """

    #: detections with a lower decision margin are dropped: background false positives score 3-6,
    #: sharp tags 100-250, tags blurred by 14 px ~70 (raise it for a busy background)
    min_decision_margin: float = 25.0
    #: "template": corners by a homography fit of the tag's ideal image, which removes the detector's
    #: ~0.1 px pixel-locking bias (about 40 % of the detection time); "none": the detector's corners
    subpixel: str = "template"

    def __post_init__(self):
        _check_types(self)
        _at_least(self, "detect", 0, "min_decision_margin")
        if self.subpixel not in ("template", "none"):
            raise CampaignError("params", "detect.subpixel", f"expected 'template' or 'none', got {self.subpixel!r}")


#: the restoration methods (shakecam.restore.METHODS, a test checks they agree; not imported:
#: loading the parameters stays free of scipy and the detector)
RESTORE_METHODS = ("gdd", "ldd", "deconv")


@dataclass(frozen=True)
class RestoreParams:
    """params.yaml ``restore``: tags lost to motion blur looked for again in the video
    (docs/restoration.md). The prediction's, the search's and the validation's settings (Wiener k,
    blur lengths, crops, position and size bounds, GDD tiles) are named constants of
    shakecam/restore.py, each with why its value."""

    #: false: nothing is restored (empty tables: the measurement has the raw detections only)
    enabled: bool = True
    #: tried in order per missing tag, the first validated one wins: "deconv" (Wiener deconvolution
    #: with the predicted blur), "ldd" (the learned model on the tag's crop), "gdd" (the learned
    #: model in tiles over the region of the frame's missing tags: the paper's GDD)
    methods: list = field(default_factory=lambda: ["deconv"])
    #: also try every method on every miss, independently: the paper's ablation
    #: (stages/restore/ablation.parquet; the restored detections stay the methods' choice)
    ablation: bool = False
    #: the learned model of "ldd" and "gdd" (`shakecam train-deblur`, docs/deblur.md)
    deblur_model: str = "models/deblur/ghost-v2.pt"

    def __post_init__(self):
        _check_types(self)
        m = self.methods
        if not all(isinstance(x, str) and x in RESTORE_METHODS for x in m) or len(set(m)) != len(m):
            raise CampaignError("params", "restore.methods",
                                f"expected distinct methods of {list(RESTORE_METHODS)}, got {m!r}")
        if not self.deblur_model:
            raise CampaignError("params", "restore.deblur_model", "expected the model file's path")


@dataclass(frozen=True)
class SyncParams:
    """params.yaml ``sync``: audio cross-correlation and the motion refinement (docs/sync.md)."""

    #: the largest start offset between two cameras searched in the audio, s
    max_offset_s: float = 60.0
    #: audio windows for the drift, s (shorter on short records, >= 1 s)
    audio_window_s: float = 4.0
    #: sync.method audio: sub-frame refinement from the table motion every camera sees (removes
    #: acoustic path delays); motion and auto always refine (the motion's coarse offset is ms-level)
    refine_with_motion: bool = True
    #: how far the motion refinement may move the audio offset, s
    max_motion_shift_s: float = 0.02
    #: above this uncertainty the drift is taken from audio and only the offset is refined, ppm
    #: (audio drift without a std); with sync.method motion, a warning that the record does not
    #: pin the drift down
    max_drift_std_ppm: float = 5.0
    #: sync.method auto: a camera whose audio cross-correlation has a lower confidence than this
    #: is synchronised by the table motion alone (confidence: shakecam.sync.AudioSync)
    min_audio_confidence: float = 0.5
    #: watch each camera's pose over the whole record from its reference tags: a camera knocked
    #: during the test is found (when, how far), re-posed from the frames after it, and named in the
    #: warnings (shakecam/camera_motion.py, docs/measurement.md); false: the rest pose throughout
    camera_motion: bool = True

    def __post_init__(self):
        _check_types(self)
        _positive(self, "sync", "max_offset_s", "audio_window_s", "max_motion_shift_s", "max_drift_std_ppm")
        if not 0.0 <= self.min_audio_confidence <= 1.0:
            raise CampaignError("params", "sync.min_audio_confidence", f"must be in [0, 1], got {self.min_audio_confidence}")


@dataclass(frozen=True)
class MeasureParams:
    """params.yaml ``measure``: single- and multi-view displacement (docs/measurement.md)."""

    #: multi-view: another camera's track is interpolated to the reference camera's time stamps
    #: only across gaps up to this many frames
    max_interp_gap_frames: int = 1
    min_views: int = 2
    #: ... and a camera read there by the 4-point or linear rule (it misses a frame next to the
    #: instant, or the record ends) counts only while that reading's error estimate is at most this
    #: (px; null: always, weighted in views of 3+)
    max_interp_error_px: float | None = 0.2
    #: detections are exposure-averaged positions; move them to mid-exposure by the track's
    #: curvature (measure.exposure_corrected; needs cameras.<name>.exposure_s)
    exposure_correction: bool = True

    def __post_init__(self):
        _check_types(self)
        _at_least(self, "measure", 0, "max_interp_gap_frames")
        _at_least(self, "measure", 2, "min_views")
        if self.max_interp_error_px is not None:
            _positive(self, "measure", "max_interp_error_px")


@dataclass(frozen=True)
class MetricsParams:
    """params.yaml ``metrics``."""

    #: "auto": three 1-s windows before the peak response of the uppermost level (the paper's
    #: mild / medium / severe seconds before resonance), or a list of [name, start_s, end_s]
    windows: str | list = "auto"
    #: the paper's virtual gap experiment on the uppermost level's measured motion in those
    #: windows, every tag of that level and pooled (shakecam.fill_check.virtual_gap_metrics; ~40 s a tag)
    virtual_gaps: bool = True

    def __post_init__(self):
        _check_types(self)
        w = self.windows
        if w != "auto" and not (isinstance(w, list) and all(
                isinstance(x, list) and len(x) == 3 and isinstance(x[0], str)
                and all(_is_number(v) for v in x[1:]) and x[1] < x[2] for x in w)):
            raise CampaignError("params", "metrics.windows", f'expected "auto" or [[name, start_s, end_s], ...], got {w!r}')


#: the smoother's model kinds (shakecam.smooth.MODEL_KINDS, a test checks they agree; not imported:
#: loading the parameters stays free of scipy)
SMOOTH_MODEL_KINDS = ("paper_cv", "wna", "wnj", "oscillators")


@dataclass(frozen=True)
class SmoothParams:
    """params.yaml ``smooth``: multi-view fusion and gap filling (docs/smoothing.md, "In the pipeline").

    Only what a lab user has a reason to change; the smoother's internal settings (held-out runs,
    calibration, iteration counts, seeds, noise floor) are named constants of shakecam/fill.py,
    each with why its value (docs/smoothing.md, "Parameters").
    """

    #: views fused as measurements with their own noise: multi-view names ("all", "cam1+cam2")
    #: and/or camera names; "single" = every camera
    views: list = field(default_factory=lambda: ["all", "single"])
    #: "always": every single-camera sample is a measurement; "gaps": only where no multi-view row
    #: exists (its pixels are already in the triangulation)
    single_views: str = "always"
    #: "auto" (held-out predictive likelihood among the candidates) or one kind: paper_cv | wna |
    #: wnj | oscillators
    model: str = "auto"
    candidates: list = field(default_factory=lambda: ["wna", "wnj", "oscillators"])
    #: the oscillator bank's frequencies, Hz (e.g. from system identification); null: Lomb-Scargle
    #: peaks of the most moving series, once per campaign
    modal_frequencies_hz: list | None = None
    #: modes of the oscillator bank when its frequencies are found from the data
    n_modes: int = 1
    #: the oscillators' (starting) damping ratio
    damping_ratio: float = 0.02
    #: also fit the oscillators' frequencies and damping by ML (about 4x slower)
    fit_modal: bool = False
    #: oscillators: add a slowly drifting offset state (random walk)
    offset: bool = False
    #: the base tags' (level 0) measured motion as the input: each model is also tried on the series
    #: minus the modes' forced response to the base acceleration (a shake table; off for a structure
    #: not driven through its base)
    base_input: bool = True
    #: the measured frames' std also carries the spread of the tags of one level (a rigid floor moves
    #: as one), in quadrature with the smoother's noise-only std (fill.level_accuracy)
    level_accuracy: bool = True

    def __post_init__(self):
        _check_types(self)
        kinds = SMOOTH_MODEL_KINDS
        if not self.views or not all(isinstance(v, str) for v in self.views):
            raise CampaignError("params", "smooth.views", f"expected a list of view names, got {self.views!r}")
        if self.single_views not in ("gaps", "always"):
            raise CampaignError("params", "smooth.single_views", f"expected 'gaps' or 'always', got {self.single_views!r}")
        if self.model not in ("auto",) + kinds:
            raise CampaignError("params", "smooth.model", f"expected 'auto' or one of {list(kinds)}, got {self.model!r}")
        if not self.candidates or not all(c in kinds for c in self.candidates):
            raise CampaignError("params", "smooth.candidates", f"expected a list of {list(kinds)}, got {self.candidates!r}")
        f = self.modal_frequencies_hz
        if f is not None and not (f and all(_is_number(v) and v > 0 for v in f)):
            raise CampaignError("params", "smooth.modal_frequencies_hz",
                                f"expected null or a list of frequencies > 0 (Hz), got {f!r}")
        _at_least(self, "smooth", 1, "n_modes")
        if not 0 < self.damping_ratio < 1:
            raise CampaignError("params", "smooth.damping_ratio", f"must be in (0, 1), got {self.damping_ratio!r}")


#: the identification methods (shakecam.sysid.METHODS, a test checks they agree; not imported:
#: loading the parameters stays free of scipy)
SYSID_METHODS = ("fdd", "sobi", "ssi")


@dataclass(frozen=True)
class SysidParams:
    """params.yaml ``sysid``: modal identification (docs/sysid.md). The free vibration's detection
    settings are named constants of shakecam/modal.py."""

    #: identification segment: "free" (the free vibration after the excitation, detected from the
    #: base level's velocity envelope), "all" or [t0_s, t1_s] on the reference clock
    segment: str | list = "free"
    #: modes to identify, capped at the number of levels above the base
    n_modes: int = 3
    methods: list = field(default_factory=lambda: list(SYSID_METHODS))
    #: [lo, hi] Hz searched by every method; null: 2 cycles per segment .. 0.95 x Nyquist
    f_range_hz: list | None = None
    #: FDD's Welch segment, s; null: from the record length
    fdd_segment_s: float | None = None

    def __post_init__(self):
        _check_types(self)
        seg = self.segment
        if not (seg in ("free", "all") or (isinstance(seg, list) and len(seg) == 2 and all(_is_number(v) for v in seg)
                                           and seg[1] > seg[0])):
            raise CampaignError("params", "sysid.segment", f"expected 'free', 'all' or [t0, t1] with t1 > t0, got {seg!r}")
        _at_least(self, "sysid", 1, "n_modes")
        if not self.methods or not all(m in SYSID_METHODS for m in self.methods):
            raise CampaignError("params", "sysid.methods",
                                f"unknown method(s) in {self.methods!r}; choose from {list(SYSID_METHODS)}")
        f = self.f_range_hz
        if f is not None and not (len(f) == 2 and all(_is_number(v) for v in f) and 0 <= f[0] < f[1]):
            raise CampaignError("params", "sysid.f_range_hz", f"expected null or [lo, hi] Hz with lo < hi, got {f!r}")
        if self.fdd_segment_s is not None:
            _positive(self, "sysid", "fdd_segment_s")


#: the typed sections, by params.yaml section name
SECTIONS = {"detect": DetectParams, "sync": SyncParams, "restore": RestoreParams, "measure": MeasureParams,
            "smooth": SmoothParams, "metrics": MetricsParams, "sysid": SysidParams}


def section_params(params: dict, name: str):
    """The typed parameters of one section (``params`` as merge_params / load_params return them)."""
    return SECTIONS[name](**params[name])


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_types(obj) -> None:
    """Each field's value against its annotation (float accepts int; ``X | None`` accepts None)."""
    kinds = {"float": (int, float), "int": (int,), "bool": (bool,), "str": (str,), "list": (list,)}
    name = _SECTION_NAMES[type(obj)]
    for f in fields(obj):
        value = getattr(obj, f.name)
        allowed = [t.strip() for t in str(f.type).split("|")]
        if value is None and "None" in allowed:
            continue
        ok = any(isinstance(value, kinds[t]) and not (t in ("float", "int") and isinstance(value, bool))
                 for t in allowed if t in kinds)
        if not ok:
            raise CampaignError("params", f"{name}.{f.name}", f"expected {' or '.join(allowed)}, got {value!r}")


def _positive(obj, section_name: str, *names: str) -> None:
    for n in names:
        if not getattr(obj, n) > 0:
            raise CampaignError("params", f"{section_name}.{n}", f"must be > 0, got {getattr(obj, n)!r}")


def _at_least(obj, section_name: str, low, *names: str) -> None:
    for n in names:
        if not getattr(obj, n) >= low:
            raise CampaignError("params", f"{section_name}.{n}", f"must be >= {low}, got {getattr(obj, n)!r}")


_SECTION_NAMES = {cls: name for name, cls in SECTIONS.items()}


DEFAULT_PARAMS: dict = {name: asdict(cls()) for name, cls in SECTIONS.items()}


def merge_params(overrides: dict | None, source: str = "params") -> dict:
    """Defaults updated with ``overrides`` (section -> key -> value); unknown keys raise CampaignError."""
    params = copy.deepcopy(DEFAULT_PARAMS)
    for section, values in (overrides or {}).items():
        if section not in params:
            continue  # other stages' sections (simulate, ...) are not ours to check
        if not isinstance(values, dict):
            raise CampaignError(source, section, "expected a mapping")
        for key, value in values.items():
            if key not in params[section]:
                raise CampaignError(source, f"{section}.{key}", f"unknown parameter; known: {sorted(params[section])}")
            params[section][key] = value
    for name, cls in SECTIONS.items():  # types and values, once, here
        try:
            cls(**params[name])
        except CampaignError as exc:
            raise CampaignError(source, exc.field, exc.problem) from None
    return params


def load_params(path: str | Path | None) -> dict:
    """Read a params.yaml (or None for defaults) and merge it over the defaults."""
    if path is None:
        return merge_params(None)
    path = Path(path)
    if not path.is_file():
        raise CampaignError(path, None, "parameters file not found")
    try:
        doc = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError:
        raise CampaignError(path, None, "not valid YAML") from None
    return merge_params(doc, str(path))


def load_params_file(path: str | Path | None) -> dict:
    """The command line's parameters: the params.yaml named, else ./params.yaml where there is
    one (a DVC project's), else the defaults."""
    if path is None and Path("params.yaml").is_file():
        path = "params.yaml"
    return load_params(path)
