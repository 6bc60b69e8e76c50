#!/usr/bin/env bash
# Session 14's last device call (after the kit's stage call; carry [".devkit/b", ".whl", ".whl_app", ".devold"]):
#   command `source .devkit/b/install.sh && OUT=$OUT bash bench/gpu_session14.sh`
# The MPPI iteration at M = 300 with the plant's peaks from compute_diagnostics (.devold/: control/mppi.py and
# control/kernels.py of b50e207, copied over a copy of this tree in /tmp/old) against world_peaks (this tree), in
# alternating processes (run-to-run spread is about 5 %), on the coarse liver (issue 15's 1.5 ms) and once on
# liver-fine; first the CUDA tests of the MPPI graph replay and the fused epilogue. Make .devold/ first:
#   mkdir -p .devold && git show b50e207:control/mppi.py > .devold/mppi.py && git show b50e207:control/kernels.py > .devold/kernels.py
# Dry run on the CPU: GPU14_DEVICE=cpu OUT=/tmp/g14 bash bench/gpu_session14.sh
set -u
DEV=${GPU14_DEVICE:-cuda}
OUT=${OUT:-/tmp/gpu14_out}
mkdir -p "$OUT"
HERE=$PWD
if [[ $DEV != cpu ]]; then
  source bench/gpu_env.sh
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_app/*.whl \
    2>/dev/null || true
  export PYTHONPATH=/tmp/site:${PYTHONPATH:-}
  M=300; REPS=200; SCH=fused_shared_fast
else
  M=2; REPS=2; SCH=serial
fi
rm -rf /tmp/old && cp -r "$HERE" /tmp/old && cp .devold/mppi.py /tmp/old/control/mppi.py \
  && cp .devold/kernels.py /tmp/old/control/kernels.py
bench() {  # $1: tree, $2: label, $3: scene
  (cd "$1" && PYTHONPATH="$1:${PYTHONPATH:-}" timeout 90 python3 -m bench.bench_mppi --device "$DEV" --scenes "$3" \
    --schedules "$SCH" --modes mppi --rollouts "$M" --reps "$REPS" 2>&1) | grep '^| liver' | sed "s/^/$2 /"
}
if [[ $DEV != cpu ]]; then
  echo "=== CUDA tests"
  PYTHONPATH="$HERE:$PYTHONPATH" timeout 120 python3 -m pytest -q -p no:cacheprovider -rA \
    tests/test_mppi.py::test_cuda_graph_replay_matches_eager_on_cuda \
    tests/test_points.py::test_fused_step_epilogue_writes_the_embedded_points_on_cuda \
    tests/test_peaks.py::test_world_peaks_match_the_diagnostics_path_on_cuda 2>&1 | grep -E "PASS|FAIL|passed|failed" \
    | tee "$OUT/pytest.txt"
fi
echo "=== coarse liver, M = $M: diagnostics (old) against world_peaks (new), alternating"
for i in 1 2 3 4; do bench /tmp/old old liver/auto; bench "$HERE" new liver/auto; done | tee "$OUT/ab_coarse.txt"
echo "=== liver-fine"
{ bench /tmp/old old liver-fine/auto; bench "$HERE" new liver-fine/auto; } | tee "$OUT/ab_fine.txt"
echo "=== done"
