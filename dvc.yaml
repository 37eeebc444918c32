# The demo campaign, end to end. `dvc repro` reruns exactly the stages whose
# dependencies (data, code, params) changed, and what follows them.
# Each stage calls one `shakecam` step; each step reads and writes files of the
# results folder (docs/architecture.md, "Results folder layout").
# A stage's code deps are every shakecam module its step imports, transitively, and
# params.py (the defaults): tests/test_structure.py checks them against shakecam.steps.STEPS.
vars:
  - campaign: data/campaigns/demo
  - results: data/results/demo

stages:
  simulate:
    cmd: shakecam simulate --scenario ${simulate.scenario} --seed ${simulate.seed} --out ${campaign} --no-progress
    deps:
      - shakecam/__init__.py
      - shakecam/calibrate.py
      - shakecam/errors.py
      - shakecam/geometry.py
      - shakecam/io.py
      - shakecam/parallel.py
      - shakecam/simulate
      - shakecam/subpixel.py
      - shakecam/transfer.py
      - shakecam/video.py
    params:
      - simulate
    outs:
      - ${campaign}

  detect:
    cmd: shakecam detect ${campaign} --out ${results} --no-progress
    deps:
      - ${campaign}/campaign.yaml
      - ${campaign}/videos
      - shakecam/__init__.py
      - shakecam/blas.py
      - shakecam/campaign.py
      - shakecam/clocks.py
      - shakecam/detect.py
      - shakecam/errors.py
      - shakecam/exposure.py
      - shakecam/geometry.py
      - shakecam/io.py
      - shakecam/layout.py
      - shakecam/params.py
      - shakecam/steps/__init__.py
      - shakecam/steps/detect.py
      - shakecam/subpixel.py
      - shakecam/transfer.py
      - shakecam/video.py
    params:
      - detect
    outs:
      - ${results}/stages/detect

  sync:
    cmd: shakecam sync ${campaign} --out ${results}
    deps:
      - ${campaign}/campaign.yaml
      - ${campaign}/videos
      - ${results}/stages/detect
      - shakecam/__init__.py
      - shakecam/blas.py
      - shakecam/camera_motion.py
      - shakecam/camera_timing.py
      - shakecam/campaign.py
      - shakecam/campaign_sync.py
      - shakecam/clocks.py
      - shakecam/dynamics.py
      - shakecam/errors.py
      - shakecam/geometry.py
      - shakecam/io.py
      - shakecam/layout.py
      - shakecam/measure.py
      - shakecam/params.py
      - shakecam/readout.py
      - shakecam/steps/__init__.py
      - shakecam/steps/sync.py
      - shakecam/subpixel.py
      - shakecam/survey.py
      - shakecam/sync.py
      - shakecam/transfer.py
      - shakecam/video.py
    params:
      - sync
    outs:
      - ${results}/sync.json
      - ${results}/poses.json

  restore:
    cmd: shakecam restore ${campaign} --out ${results}
    deps:
      - ${campaign}/campaign.yaml
      - ${campaign}/videos
      - ${results}/stages/detect
      - ${results}/sync.json
      - ${results}/poses.json
      - shakecam/__init__.py
      - shakecam/blas.py
      - shakecam/calibrate.py
      - shakecam/camera_motion.py
      - shakecam/camera_timing.py
      - shakecam/campaign.py
      - shakecam/clocks.py
      - shakecam/deblur/__init__.py
      - shakecam/deblur/dataset.py
      - shakecam/deblur/model.py
      - shakecam/deblur/train.py
      - shakecam/detect.py
      - shakecam/errors.py
      - shakecam/geometry.py
      - shakecam/io.py
      - shakecam/layout.py
      - shakecam/parallel.py
      - shakecam/params.py
      - shakecam/restore.py
      - shakecam/simulate
      - shakecam/steps/__init__.py
      - shakecam/steps/common.py
      - shakecam/steps/restore.py
      - shakecam/subpixel.py
      - shakecam/survey.py
      - shakecam/transfer.py
      - shakecam/video.py
      # the learned model's file is named by restore.deblur_model (a new version is a new
      # name), not a dep: that would make train-deblur an ancestor of the demo
    params:
      - detect
      - restore
    outs:
      - ${results}/stages/restore

  measure:
    cmd: shakecam measure ${campaign} --out ${results}
    deps:
      - ${campaign}/campaign.yaml
      - ${results}/stages/detect
      - ${results}/stages/restore
      - ${results}/sync.json
      - ${results}/poses.json
      - shakecam/__init__.py
      - shakecam/blas.py
      - shakecam/camera_motion.py
      - shakecam/camera_timing.py
      - shakecam/campaign.py
      - shakecam/clocks.py
      - shakecam/dynamics.py
      - shakecam/errors.py
      - shakecam/geometry.py
      - shakecam/io.py
      - shakecam/layout.py
      - shakecam/measure.py
      - shakecam/params.py
      - shakecam/steps/__init__.py
      - shakecam/steps/common.py
      - shakecam/steps/measure.py
      - shakecam/subpixel.py
      - shakecam/survey.py
      - shakecam/transfer.py
      - shakecam/video.py
    params:
      - measure
    outs:
      - ${results}/detections
      - ${results}/stages/measure

  smooth:
    cmd: shakecam smooth ${campaign} --out ${results}
    deps:
      - ${campaign}/campaign.yaml
      - ${results}/stages/detect
      - ${results}/detections
      - ${results}/stages/measure
      - shakecam/__init__.py
      - shakecam/blas.py
      - shakecam/camera_timing.py
      - shakecam/campaign.py
      - shakecam/clocks.py
      - shakecam/dynamics.py
      - shakecam/errors.py
      - shakecam/fill.py
      - shakecam/geometry.py
      - shakecam/io.py
      - shakecam/layout.py
      - shakecam/measure.py
      - shakecam/params.py
      - shakecam/smooth.py
      - shakecam/steps/__init__.py
      - shakecam/steps/common.py
      - shakecam/steps/smooth.py
      - shakecam/subpixel.py
      - shakecam/survey.py
      - shakecam/transfer.py
      - shakecam/video.py
    params:
      - smooth
    outs:
      - ${results}/displacement.parquet
      - ${results}/stages/smooth

  sysid:
    cmd: shakecam sysid ${campaign} --out ${results}
    deps:
      - ${campaign}/campaign.yaml
      - ${results}/displacement.parquet
      - shakecam/__init__.py
      - shakecam/blas.py
      - shakecam/campaign.py
      - shakecam/errors.py
      - shakecam/geometry.py
      - shakecam/io.py
      - shakecam/layout.py
      - shakecam/modal.py
      - shakecam/params.py
      - shakecam/steps/__init__.py
      - shakecam/steps/sysid.py
      - shakecam/sysid.py
    params:
      - sysid
    outs:
      - ${results}/modal.json
      - ${results}/stages/sysid

  evaluate:
    cmd: shakecam evaluate ${campaign} ${results}
    deps:
      - ${campaign}
      - ${results}/detections
      - ${results}/stages/restore
      - ${results}/displacement.parquet
      - ${results}/modal.json
      - ${results}/sync.json
      - ${results}/poses.json
      - shakecam/__init__.py
      - shakecam/blas.py
      - shakecam/camera_motion.py
      - shakecam/camera_timing.py
      - shakecam/campaign.py
      - shakecam/clocks.py
      - shakecam/conditions.py
      - shakecam/dynamics.py
      - shakecam/errors.py
      - shakecam/evaluate.py
      - shakecam/fill.py
      - shakecam/fill_check.py
      - shakecam/geometry.py
      - shakecam/io.py
      - shakecam/layout.py
      - shakecam/measure.py
      - shakecam/metrics.py
      - shakecam/modal.py
      - shakecam/parallel.py
      - shakecam/params.py
      - shakecam/report.py
      - shakecam/smooth.py
      - shakecam/steps/__init__.py
      - shakecam/steps/common.py
      - shakecam/steps/metrics.py
      - shakecam/subpixel.py
      - shakecam/survey.py
      - shakecam/sync.py
      - shakecam/sysid.py
      - shakecam/transfer.py
      - shakecam/video.py
    params:  # metrics.json records every parameter (provenance)
      - detect
      - sync
      - restore
      - measure
      - smooth
      - sysid
      - metrics
    metrics:
      - ${results}/metrics.json
    outs:
      - ${results}/report.html

  # ---- the lab's campaign registry (params.yaml `lab:`; docs/lab.md): the same steps per
  # campaign through foreach stages, so `dvc repro` processes every listed campaign and reruns
  # only what changed (a new campaign runs its own stages; a sysid: change reruns lab-sysid
  # and lab-evaluate of every campaign, never detection).
  lab-simulate:
    foreach: ${lab.simulated}
    do:
      cmd: shakecam simulate --scenario ${item.scenario} --seed ${item.seed} --out data/campaigns/${key} --no-progress
      deps:
        - shakecam/__init__.py
        - shakecam/calibrate.py
        - shakecam/errors.py
        - shakecam/geometry.py
        - shakecam/io.py
        - shakecam/parallel.py
        - shakecam/simulate
        - shakecam/subpixel.py
        - shakecam/transfer.py
        - shakecam/video.py
      outs:
        - data/campaigns/${key}

  lab-import:
    foreach: ${lab.imported}
    do:
      cmd: rm -rf data/campaigns/${key} && cp -R ${item} data/campaigns/${key} && chmod -R u+w data/campaigns/${key}
      deps:
        - ${item}
      outs:
        - data/campaigns/${key}

  lab-detect:
    foreach: ${lab.campaigns}
    do:
      cmd: shakecam detect data/campaigns/${item} --out data/results/${item} --no-progress
      deps:
        - data/campaigns/${item}/campaign.yaml
        - data/campaigns/${item}/videos
        - shakecam/__init__.py
        - shakecam/blas.py
        - shakecam/campaign.py
        - shakecam/clocks.py
        - shakecam/detect.py
        - shakecam/errors.py
        - shakecam/exposure.py
        - shakecam/geometry.py
        - shakecam/io.py
        - shakecam/layout.py
        - shakecam/params.py
        - shakecam/steps/__init__.py
        - shakecam/steps/detect.py
        - shakecam/subpixel.py
        - shakecam/transfer.py
        - shakecam/video.py
      params:
        - detect
      outs:
        - data/results/${item}/stages/detect

  lab-sync:
    foreach: ${lab.campaigns}
    do:
      cmd: shakecam sync data/campaigns/${item} --out data/results/${item}
      deps:
        - data/campaigns/${item}/campaign.yaml
        - data/campaigns/${item}/videos
        - data/results/${item}/stages/detect
        - shakecam/__init__.py
        - shakecam/blas.py
        - shakecam/camera_motion.py
        - shakecam/camera_timing.py
        - shakecam/campaign.py
        - shakecam/campaign_sync.py
        - shakecam/clocks.py
        - shakecam/dynamics.py
        - shakecam/errors.py
        - shakecam/geometry.py
        - shakecam/io.py
        - shakecam/layout.py
        - shakecam/measure.py
        - shakecam/params.py
        - shakecam/readout.py
        - shakecam/steps/__init__.py
        - shakecam/steps/sync.py
        - shakecam/subpixel.py
        - shakecam/survey.py
        - shakecam/sync.py
        - shakecam/transfer.py
        - shakecam/video.py
      params:
        - sync
      outs:
        - data/results/${item}/sync.json
        - data/results/${item}/poses.json

  lab-restore:
    foreach: ${lab.campaigns}
    do:
      cmd: shakecam restore data/campaigns/${item} --out data/results/${item}
      deps:
        - data/campaigns/${item}/campaign.yaml
        - data/campaigns/${item}/videos
        - data/results/${item}/stages/detect
        - data/results/${item}/sync.json
        - data/results/${item}/poses.json
        - shakecam/__init__.py
        - shakecam/blas.py
        - shakecam/calibrate.py
        - shakecam/camera_motion.py
        - shakecam/camera_timing.py
        - shakecam/campaign.py
        - shakecam/clocks.py
        - shakecam/deblur/__init__.py
        - shakecam/deblur/dataset.py
        - shakecam/deblur/model.py
        - shakecam/deblur/train.py
        - shakecam/detect.py
        - shakecam/errors.py
        - shakecam/geometry.py
        - shakecam/io.py
        - shakecam/layout.py
        - shakecam/parallel.py
        - shakecam/params.py
        - shakecam/restore.py
        - shakecam/simulate
        - shakecam/steps/__init__.py
        - shakecam/steps/common.py
        - shakecam/steps/restore.py
        - shakecam/subpixel.py
        - shakecam/survey.py
        - shakecam/transfer.py
        - shakecam/video.py
      params:
        - detect
        - restore
      outs:
        - data/results/${item}/stages/restore

  lab-measure:
    foreach: ${lab.campaigns}
    do:
      cmd: shakecam measure data/campaigns/${item} --out data/results/${item}
      deps:
        - data/campaigns/${item}/campaign.yaml
        - data/results/${item}/stages/detect
        - data/results/${item}/stages/restore
        - data/results/${item}/sync.json
        - data/results/${item}/poses.json
        - shakecam/__init__.py
        - shakecam/blas.py
        - shakecam/camera_motion.py
        - shakecam/camera_timing.py
        - shakecam/campaign.py
        - shakecam/clocks.py
        - shakecam/dynamics.py
        - shakecam/errors.py
        - shakecam/geometry.py
        - shakecam/io.py
        - shakecam/layout.py
        - shakecam/measure.py
        - shakecam/params.py
        - shakecam/steps/__init__.py
        - shakecam/steps/common.py
        - shakecam/steps/measure.py
        - shakecam/subpixel.py
        - shakecam/survey.py
        - shakecam/transfer.py
        - shakecam/video.py
      params:
        - measure
      outs:
        - data/results/${item}/detections
        - data/results/${item}/stages/measure

  lab-smooth:
    foreach: ${lab.campaigns}
    do:
      cmd: shakecam smooth data/campaigns/${item} --out data/results/${item}
      deps:
        - data/campaigns/${item}/campaign.yaml
        - data/results/${item}/stages/detect
        - data/results/${item}/detections
        - data/results/${item}/stages/measure
        - shakecam/__init__.py
        - shakecam/blas.py
        - shakecam/camera_timing.py
        - shakecam/campaign.py
        - shakecam/clocks.py
        - shakecam/dynamics.py
        - shakecam/errors.py
        - shakecam/fill.py
        - shakecam/geometry.py
        - shakecam/io.py
        - shakecam/layout.py
        - shakecam/measure.py
        - shakecam/params.py
        - shakecam/smooth.py
        - shakecam/steps/__init__.py
        - shakecam/steps/common.py
        - shakecam/steps/smooth.py
        - shakecam/subpixel.py
        - shakecam/survey.py
        - shakecam/transfer.py
        - shakecam/video.py
      params:
        - smooth
      outs:
        - data/results/${item}/displacement.parquet
        - data/results/${item}/stages/smooth

  lab-sysid:
    foreach: ${lab.campaigns}
    do:
      cmd: shakecam sysid data/campaigns/${item} --out data/results/${item}
      deps:
        - data/campaigns/${item}/campaign.yaml
        - data/results/${item}/displacement.parquet
        - shakecam/__init__.py
        - shakecam/blas.py
        - shakecam/campaign.py
        - shakecam/errors.py
        - shakecam/geometry.py
        - shakecam/io.py
        - shakecam/layout.py
        - shakecam/modal.py
        - shakecam/params.py
        - shakecam/steps/__init__.py
        - shakecam/steps/sysid.py
        - shakecam/sysid.py
      params:
        - sysid
      outs:
        - data/results/${item}/modal.json
        - data/results/${item}/stages/sysid

  lab-evaluate:
    foreach: ${lab.campaigns}
    do:
      cmd: shakecam evaluate data/campaigns/${item} data/results/${item}
      deps:
        - data/campaigns/${item}
        - data/results/${item}/detections
        - data/results/${item}/stages/restore
        - data/results/${item}/displacement.parquet
        - data/results/${item}/modal.json
        - data/results/${item}/sync.json
        - data/results/${item}/poses.json
        - shakecam/__init__.py
        - shakecam/blas.py
        - shakecam/camera_motion.py
        - shakecam/camera_timing.py
        - shakecam/campaign.py
        - shakecam/clocks.py
        - shakecam/conditions.py
        - shakecam/dynamics.py
        - shakecam/errors.py
        - shakecam/evaluate.py
        - shakecam/fill.py
        - shakecam/fill_check.py
        - shakecam/geometry.py
        - shakecam/io.py
        - shakecam/layout.py
        - shakecam/measure.py
        - shakecam/metrics.py
        - shakecam/modal.py
        - shakecam/parallel.py
        - shakecam/params.py
        - shakecam/report.py
        - shakecam/smooth.py
        - shakecam/steps/__init__.py
        - shakecam/steps/common.py
        - shakecam/steps/metrics.py
        - shakecam/subpixel.py
        - shakecam/survey.py
        - shakecam/sync.py
        - shakecam/sysid.py
        - shakecam/transfer.py
        - shakecam/video.py
      params:  # metrics.json records every parameter (provenance)
        - detect
        - sync
        - restore
        - measure
        - smooth
        - sysid
        - metrics
      metrics:
        - data/results/${item}/metrics.json
      outs:
        - data/results/${item}/report.html

  # The deblurring model (issue: restore tags lost to blur). Not an ancestor of the demo:
  # the shipped model lives in git (models/deblur/); `dvc repro train-deblur` retrains it.
  dataset:
    cmd: shakecam dataset --name ${deblur.dataset} --seed ${deblur.seed} --n-train ${deblur.n_train} --n-val ${deblur.n_val} --n-test ${deblur.n_test}
    deps:
      - shakecam/__init__.py
      - shakecam/calibrate.py
      - shakecam/deblur/__init__.py
      - shakecam/deblur/dataset.py
      - shakecam/errors.py
      - shakecam/geometry.py
      - shakecam/io.py
      - shakecam/parallel.py
      - shakecam/simulate
      - shakecam/subpixel.py
      - shakecam/transfer.py
      - shakecam/video.py
    params:
      - deblur.dataset
      - deblur.seed
      - deblur.n_train
      - deblur.n_val
      - deblur.n_test
    outs:
      - data/datasets/${deblur.dataset}

  train-deblur:
    # one torch thread, deterministic kernels, a step budget: a rerun gives the same weights
    cmd: >-
      OMP_NUM_THREADS=1 shakecam train-deblur --dataset data/datasets/${deblur.dataset}
      --out models/deblur/ghost-v2.pt --max-steps ${deblur.max_steps} --minutes ${deblur.max_minutes}
      --seed ${deblur.seed}
    deps:
      - data/datasets/${deblur.dataset}
      - shakecam/__init__.py
      - shakecam/blas.py
      - shakecam/calibrate.py
      - shakecam/deblur/__init__.py
      - shakecam/deblur/dataset.py
      - shakecam/deblur/model.py
      - shakecam/deblur/train.py
      - shakecam/detect.py
      - shakecam/errors.py
      - shakecam/geometry.py
      - shakecam/io.py
      - shakecam/params.py
      - shakecam/parallel.py
      - shakecam/simulate
      - shakecam/subpixel.py
      - shakecam/transfer.py
      - shakecam/video.py
    params:
      - deblur.seed
      - deblur.max_steps
      - deblur.max_minutes
    outs:
      - models/deblur/ghost-v2.pt:
          cache: false
      - models/deblur/ghost-v2.json:
          cache: false
    plots:
      - models/deblur/ghost-v2.train.jsonl:
          cache: false

artifacts:
  ghost-deblur:
    path: models/deblur/ghost-v2.pt
    type: model
    desc: Ghost-DeblurGAN-style generator for blurred AprilTag crops (docs/deblur.md)
