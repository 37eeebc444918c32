# The demo campaign, end to end. `dvc repro` reruns exactly the stages whose
# dependencies (data, code, params) changed, and what follows them.
# Each stage calls one `shakecam` step; each step reads and writes files of the
# results folder (docs/architecture.md, "Results folder layout").
vars:
  - campaign: data/campaigns/demo
  - results: data/results/demo

stages:
  simulate:
    cmd: shakecam simulate --scenario ${simulate.scenario} --seed ${simulate.seed} --out ${campaign} --no-progress
    deps:
      - shakecam/simulate
    params:
      - simulate
    outs:
      - ${campaign}

  detect:
    cmd: shakecam detect ${campaign} --out ${results} --no-progress
    deps:
      - ${campaign}/campaign.yaml
      - ${campaign}/videos
      - shakecam/detect.py
      - shakecam/video.py
      - shakecam/clocks.py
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
      - shakecam/sync.py
      - shakecam/geometry.py
      - shakecam/measure.py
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
      - shakecam/restore.py
    params:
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
      - shakecam/measure.py
      - shakecam/geometry.py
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
      - shakecam/fill.py
      - shakecam/smooth.py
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
      - shakecam/modal.py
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
      - ${results}/displacement.parquet
      - ${results}/modal.json
      - ${results}/sync.json
      - ${results}/poses.json
      - shakecam/metrics.py
      - shakecam/evaluate.py
      - shakecam/report.py
    params:
      - metrics
    metrics:
      - ${results}/metrics.json
    outs:
      - ${results}/report.html

  # The deblurring model (issue: restore tags lost to blur). Not an ancestor of the demo:
  # the shipped model lives in git (models/deblur/); `dvc repro train-deblur` retrains it.
  dataset:
    cmd: shakecam dataset --name ${deblur.dataset} --seed ${deblur.seed} --n-train ${deblur.n_train} --n-val ${deblur.n_val} --n-test ${deblur.n_test}
    deps:
      - shakecam/deblur/dataset.py
      - shakecam/simulate/render.py
    params:
      - deblur.dataset
      - deblur.seed
      - deblur.n_train
      - deblur.n_val
      - deblur.n_test
    outs:
      - data/datasets/${deblur.dataset}

  train-deblur:
    cmd: shakecam train-deblur --dataset data/datasets/${deblur.dataset} --out models/deblur/ghost-v1.pt --minutes ${deblur.minutes} --seed ${deblur.seed}
    deps:
      - data/datasets/${deblur.dataset}
      - shakecam/deblur/model.py
      - shakecam/deblur/train.py
    params:
      - deblur.minutes
    outs:
      - models/deblur/ghost-v1.pt:
          cache: false
      - models/deblur/ghost-v1.json:
          cache: false
    plots:
      - models/deblur/ghost-v1.train.jsonl:
          cache: false

artifacts:
  ghost-deblur:
    path: models/deblur/ghost-v1.pt
    type: model
    desc: Ghost-DeblurGAN-style generator for blurred AprilTag crops (docs/deblur.md)
