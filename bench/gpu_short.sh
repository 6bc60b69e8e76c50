#!/usr/bin/env bash
# A GPU call for a device budget under 8 minutes (after the kit's stage call): issue 11's CUDA runs first, then
# the fine liver's time per MPPI iteration. Run from the repository root:
#   device call: carry [".devkit/b", ".whl"], command `source .devkit/b/install.sh && bash bench/gpu_short.sh`
# Steps: 1. the CUDA experiment, liver part: liver-fine x 5 seeds per configuration and triangulation-fine x 5
# (patch: 5 seeds per target, M = 300 only); 2. bench_mppi: liver-fine and the 16 mm liver at the default cap per
# mesh and M, M = 300 / 700, 2 x 2 predictor; 3. the same for liver-fine with a 1 x 2 predictor.
# $OUT: exp.tgz, b22/, b12/ (5 files). Dry run: GPU_SHORT_DEVICE=cpu GPU_SHORT_TINY=1 OUT=/tmp/gsh bash bench/gpu_short.sh
set -u
DEV=${GPU_SHORT_DEVICE:-cuda}
OUT=${OUT:-/tmp/gpu_short_out}
source bench/gpu_env.sh
git log -1 --format='commit %h' 2>/dev/null || true
S=$(date +%s)
if [[ ${GPU_SHORT_TINY:-0} == 1 ]]; then
  EXP=(--repeats 1 --plain-repeats 0 --rollout-sweep 16 --sweep-repeats 0 --no-liver --no-triangulation --max-iterations 2)
  M=(2); SC=(liver/auto); SCH=serial; T=(60 60 60)
else
  EXP=(--repeats 5 --plain-repeats 0 --rollout-sweep 300 --sweep-repeats 0 --liver-repeats 5 --no-liver-plain)
  M=(300 700); SC=(liver-fine/auto liver/auto); SCH=fused_shared_fast; T=(${GPU_SHORT_T_EXP:-210} 130 60)
fi
echo "=== experiment"
timeout --signal=INT --kill-after=10 "${T[0]}" python3 -m app.cli experiment --device "$DEV" "${EXP[@]}" \
  --out-dir "$OUT/exp" 2>&1 | grep -E "ok|FAIL|REFUSED|wrote|error" | tail -n 40
(cd "$OUT" && tar czf exp.tgz exp && rm -rf exp)
echo "=== bench 2x2 ($(( $(date +%s) - S ))s)"
timeout --signal=INT "${T[1]}" python3 -m bench.bench_mppi --device "$DEV" --scenes "${SC[@]}" --schedules "$SCH" \
  --modes mppi --rollouts "${M[@]}" --reps 10 --out "$OUT/b22" 2>&1 | grep "^|" | tail -n 8
echo "=== bench 1x2 ($(( $(date +%s) - S ))s)"
timeout --signal=INT "${T[2]}" python3 -m bench.bench_mppi --device "$DEV" --predictor 1x2 --scenes "${SC[0]}" \
  --schedules "$SCH" --modes mppi --rollouts "${M[@]}" --reps 10 --out "$OUT/b12" 2>&1 | grep "^|" | tail -n 6
echo "=== done ($(( $(date +%s) - S ))s)"
