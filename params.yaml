# Parameters of the demo pipeline, one section per dvc.yaml stage. Defaults and meaning:
# shakecam/params.py (pipeline) and shakecam/simulate/scenarios.py (simulator).
simulate:
  scenario: demo
  seed: 0
detect:  # AprilTag detection (docs/detection.md); internal settings: shakecam.detect.DetectorConfig
  min_decision_margin: 25.0  # weaker detections dropped (false positives 3-6, sharp tags 100-250)
  subpixel: template  # template: corners fitted to the tag's ideal image (no ~0.1 px bias); none: faster
sync:
  max_offset_s: 60.0
  audio_window_s: 4.0
  refine_with_motion: true
  max_motion_shift_s: 0.02
  max_drift_std_ppm: 5.0
  min_audio_confidence: 0.5  # auto: weaker audio -> the table motion alone
  camera_motion: true  # watch each camera's pose over the record; a moved camera is re-posed (docs/measurement.md)
measure:
  max_interp_gap_frames: 1
  min_views: 2
  max_interp_error_px: 0.2
  exposure_correction: true
smooth:  # fusion and gap filling (docs/smoothing.md); internal settings: shakecam/fill.py constants
  views: [all, single]  # fused views: multi-view names and/or cameras; single = every camera
  single_views: always  # always: every single-camera sample; gaps: only where no multi-view row
  model: auto  # auto (held-out selection among candidates) | paper_cv | wna | wnj | oscillators
  candidates: [wna, wnj, oscillators]
  modal_frequencies_hz: null  # oscillator bank, Hz; null: Lomb-Scargle peaks of the data
  n_modes: 1  # oscillators when the frequencies come from the data
  damping_ratio: 0.02  # the oscillators' starting damping ratio
  fit_modal: false  # also fit f and zeta by ML (about 4x slower)
  offset: false  # oscillators: a drifting offset state
  base_input: true  # the base tags' motion as the input (a shake table)
  level_accuracy: true  # measured frames' std also carries the spread of a level's tags
metrics:
  windows: auto
  virtual_gaps: true
sysid:
  segment: free
  n_modes: 3
  methods: [fdd, sobi, ssi]
  f_range_hz: null
  fdd_segment_s: null
restore:  # tags lost to motion blur (docs/restoration.md); internal settings: shakecam/restore.py constants
  enabled: true  # false: no restoration, the raw detections only
  methods: [deconv]  # tried in order, the first validated wins: deconv | ldd | gdd
  # the paper's ablation (raw / +GDD / +GLDD / +deconv) from this one run: every miss also tried
  # by gdd, ldd and deconv independently (stages/restore/ablation.parquet; +~100 s on the demo)
  ablation: true
  deblur_model: models/deblur/ghost-v2.pt  # the learned model of ldd and gdd (shakecam train-deblur)
# the deblurring model's dataset and training (dvc stages dataset / train-deblur;
# not part of the demo's path: the shipped model is in models/deblur/)
deblur:
  dataset: tags-v1
  seed: 0
  n_train: 16000
  n_val: 500
  n_test: 1500
  # training budget in optimisation steps (batch 16): repeatable, unlike a wall-clock budget;
  # 2800 steps: 28 CPU-min (47 min wall at load 3-6) on one core of the dev machine (docs/deblur.md)
  max_steps: 2800
  # wall-clock cap in minutes, 0 = none (a cap that stops a run makes it machine-dependent)
  max_minutes: 0
# The lab's campaign registry (dvc.yaml lab-* foreach stages; `shakecam run-all --registry
# params.yaml` reads the same list). `simulated`: campaigns the simulator makes; a real campaign
# is added with `dvc add data/campaigns/NAME` and listed in `campaigns` only. Never `demo`.
lab:
  simulated:
    smoke-s0: {scenario: smoke, seed: 0}
    rolling-s0: {scenario: rolling, seed: 0}
  # campaigns made elsewhere, copied in from git: an independent simulator's 4 s campaign (2 stories,
  # 640x360 at 30 fps, audio offset and drift), so its figures are tracked beside ours
  imported:
    tiny-independent: tests/data/tiny-independent
  campaigns: [smoke-s0, rolling-s0, tiny-independent]
