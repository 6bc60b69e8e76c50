#!/usr/bin/env bash
# A short GPU call (after the kit's stage call) for issue 15's coarse-liver target (1.5 ms at M = 300): lanes per
# world and colour cap of the fused step, session 9's lead (128 lanes: 1.546 ms against 1.594 at the default on an
# H200). Run from the repository root:
#   device call: carry [".devkit/b", ".whl"], command `source .devkit/b/install.sh && bash bench/gpu_lanes.sh`
# $OUT: coarse.txt, fine.txt (and their bench_mppi.json folders), grasp.txt: bench_grasp with its phase breakdown.
# About 90 s of GPU time after the install.
# Dry run: GPU_LANES_DEVICE=cpu OUT=/tmp/gl bash bench/gpu_lanes.sh (CPU: serial only, M = 2)
set -u
DEV=${GPU_LANES_DEVICE:-cuda}
OUT=${OUT:-/tmp/gpu_lanes_out}
source bench/gpu_env.sh
if [[ $DEV != cpu ]]; then
  SCH=(); for b in 96 112 128 144 160 192 224; do SCH+=("fused_shared_fast:$b"); done; SCH+=(fused_shared_fast)
  FINE=(fused_shared_fast:128 fused_shared_fast:192 fused_shared_fast:256 fused_shared_fast:384 fused_shared_fast)
  M=300; FM=(300 700)
else
  SCH=(serial); FINE=(serial); M=2; FM=(2)
fi
echo "=== coarse liver, M = $M: lanes x colour cap"
timeout --kill-after=10 200 python3 -m bench.bench_mppi --device "$DEV" --scenes liver/auto liver/96 liver/128 \
  --schedules "${SCH[@]}" --modes mppi --rollouts "$M" --out "$OUT/coarse" 2>&1 | grep -v Warning \
  | tee "$OUT/coarse.txt" | grep '^| liver'
echo "=== fine liver: lanes"
timeout --kill-after=10 200 python3 -m bench.bench_mppi --device "$DEV" --scenes liver-fine/auto \
  --schedules "${FINE[@]}" --modes mppi --rollouts "${FM[@]}" --out "$OUT/fine" 2>&1 | grep -v Warning \
  | tee "$OUT/fine.txt" | grep '^| liver'
echo "=== grasp selection on liver-fine: where its time goes (coarse / refined, models / settle+probe / servo)"
if [[ $DEV != cpu ]]; then GR=(--fine --scenarios liver_1 liver_4 --repeats 1); else GR=(--scenarios liver_1 --candidates 2 --repeats 1); fi
timeout --signal=INT --kill-after=10 120 python3 -m bench.bench_grasp --device "$DEV" "${GR[@]}" 2>&1 | grep -v Warning \
  | tee "$OUT/grasp.txt" | tail -n 8
