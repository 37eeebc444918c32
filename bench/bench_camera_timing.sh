#!/bin/bash
# docs/camera-timing.md's "Measured" table: the rolling and smoke campaigns (seed 0) run as given, without
# cam2's readout (rolling), and without any exposure or readout; per run the readout estimates, cam2's offset
# error and the roof's fused x RMSE (metrics.json). ~4.5 min on 2 cores (2 simulations, 5 runs).
#
#     bench/bench_camera_timing.sh [WORK]   (default /tmp/shakecam-camera-timing)
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-/tmp/shakecam-camera-timing}
mkdir -p "$W"
for scen in rolling smoke; do
  src=$W/$scen-s0
  [ -f "$src/campaign.yaml" ] || .venv/bin/shakecam simulate --scenario $scen --seed 0 --out "$src" --no-progress > /dev/null
  for v in knows readout all; do
    if [ $scen = smoke ] && [ $v = readout ]; then continue; fi
    c=$W/$scen-$v
    rm -rf "$c" "$W/res-$scen-$v"; mkdir -p "$c"
    for sub in videos truth reference; do if [ -e "$src/$sub" ]; then ln -s "$src/$sub" "$c/$sub"; fi; done
    cp "$src/campaign.yaml" "$c/campaign.yaml"
    # cam2's readout line (the cameras are two-space keys, their fields four-space ones)
    if [ $v = readout ]; then sed -i '/^  cam2:/,/^  cam[^2]/{/rolling_shutter_readout_s/d}' "$c/campaign.yaml"; fi
    if [ $v = all ]; then sed -i '/rolling_shutter_readout_s/d; /exposure_s/d' "$c/campaign.yaml"; fi
    .venv/bin/shakecam run "$c" --out "$W/res-$scen-$v" --evaluate --no-progress > "$W/$scen-$v.log" 2>&1
    .venv/bin/python - "$W/res-$scen-$v" <<'PY'
import json, sys
r = sys.argv[1]
m, s = json.load(open(r + "/metrics.json")), json.load(open(r + "/sync.json"))
ro = {k: (v.get("readout_estimate") or {}) for k, v in s.items()}
est = ", ".join(f"{k} {1e3 * e['rolling_shutter_readout_s']:.2f} +- {1e3 * e['rolling_shutter_readout_std_s']:.2f} ms"
                for k, e in ro.items() if e.get("rolling_shutter_readout_s") is not None)
de = m["truth"]["displacement_error"]["fused:smoothed"]
print(f"{r.split('/')[-1]:20s} cam2 offset error {m['truth']['sync_error']['cam2']['offset_error_ms']:+.3f} ms; "
      f"readout estimates: {est or 'none'}; roof fused x {de['0']['rmse_x_mm']:.4f} / {de['1']['rmse_x_mm']:.4f} mm")
PY
  done
done
