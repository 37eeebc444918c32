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
sync:
  max_offset_s: 60.0
  audio_window_s: 4.0
  refine_with_motion: true
  max_motion_shift_s: 0.02
  max_drift_std_ppm: 5.0
measure:
  max_interp_gap_frames: 1
  min_views: 2
metrics:
  windows: auto
