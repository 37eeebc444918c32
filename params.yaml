# Parameters of the demo pipeline, one section per dvc.yaml stage. Defaults and meaning:
# shakecam/params.py (pipeline) and shakecam/simulate/scenarios.py (simulator).
simulate:
  scenario: demo
  seed: 0
detect:
  quad_decimate_full: 2.0
  quad_decimate_crop: 2.0
  crop_retry_decimate: 1.0
  min_decision_margin: 25.0
  max_hamming: 1
  full_frame_every: 30
  subpixel: template
sync:
  max_offset_s: 60.0
  audio_window_s: 4.0
  refine_with_motion: true
  max_motion_shift_s: 0.02
  max_drift_std_ppm: 5.0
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
restore:
  enabled: true
  methods: [deconv]
  # the paper's ablation (raw / +GDD / +GLDD / +deconv) from this one run: every miss also tried
  # by gdd, ldd and deconv independently (stages/restore/ablation.parquet; +~100 s on the demo)
  ablation: true
  gdd_tile_px: 192
  gdd_overlap_px: 32
  gdd_margin_px: 16.0
  deblur_model: models/deblur/ghost-v2.pt
  tags: tracked
  wiener_k: [0.01, 0.03]
  length_factors: [1.0, 0.96, 1.04, 0.92, 1.08, 0.88, 1.12]
  quad_decimates: [2.0, 1.0]
  all_lengths: false
  max_gap_frames: 15
  cross_camera: true
  n_sigma: 3.0
  position_floor_px: 2.0
  max_position_error_px: 15.0
  max_position_side_frac: 0.5
  size_tolerance: 0.25
  min_blur_px: 2.0
  max_blur_px: 80.0
  output_encoding: linear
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
