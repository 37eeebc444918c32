# The demo campaign, end to end. `dvc repro` reruns exactly the stages whose
# dependencies (data, code, params) changed, and what follows them.
stages:
  simulate:
    cmd: shakecam simulate --scenario ${simulate.scenario} --seed ${simulate.seed} --out data/campaigns/demo --no-progress
    deps:
      - shakecam/simulate
    params:
      - simulate
    outs:
      - data/campaigns/demo
  detect:
    cmd: shakecam detect data/campaigns/demo --out data/results/demo --no-progress
    deps:
      - data/campaigns/demo/campaign.yaml
      - data/campaigns/demo/videos
      - shakecam/detect.py
      - shakecam/video.py
      - shakecam/clocks.py
    params:
      - detect
    outs:
      - data/results/demo/stages/detect
  sync:
    cmd: shakecam sync data/campaigns/demo --out data/results/demo
    deps:
      - data/campaigns/demo/campaign.yaml
      - data/campaigns/demo/videos
      - data/results/demo/stages/detect
      - shakecam/sync.py
      - shakecam/geometry.py
      - shakecam/measure.py
    params:
      - sync
    outs:
      - data/results/demo/sync.json
      - data/results/demo/poses.json
  measure:
    cmd: shakecam measure data/campaigns/demo --out data/results/demo
    deps:
      - data/campaigns/demo/campaign.yaml
      - data/results/demo/stages/detect
      - data/results/demo/sync.json
      - data/results/demo/poses.json
      - shakecam/measure.py
      - shakecam/geometry.py
    params:
      - measure
    outs:
      - data/results/demo/detections
      - data/results/demo/displacement.parquet
  evaluate:
    cmd: shakecam evaluate data/campaigns/demo data/results/demo
    deps:
      - data/campaigns/demo
      - data/results/demo/detections
      - data/results/demo/displacement.parquet
      - data/results/demo/sync.json
      - data/results/demo/poses.json
      - shakecam/metrics.py
      - shakecam/evaluate.py
    params:
      - metrics
    metrics:
      - data/results/demo/metrics.json:
          cache: false
