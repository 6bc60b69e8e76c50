#!/usr/bin/env bash
# Session 10's GPU work (reordered in session 11), in two back-to-back device calls after the kit's stage call (run from the repository root):
#   call 1: carry [".devkit/b", ".whl", ".whl_app"], timeout_s 600,
#           command `source .devkit/b/install.sh && bash bench/gpu_session10.sh bench`
#   call 2 (at once, while the machine is warm): carry [], timeout_s 600,
#           command `bash bench/gpu_session10.sh collect`
# bench, in this order: (0) the CUDA tests of the screened peaks and the epilogue; (1) coarse liver at M = 300, lanes
#   per world 96..192 against the default (issue 15's 1.5 ms), (1b) the same with the screened peaks (off by default since session 13), and liver-fine; (3) grasp
#   selection on liver-fine with its phases (issue 14's 2 s), and at a quarter of the budget; (3b, not MINI) the
#   identification's replay (bench_identify: a region's copies in one world are one thread block); (2) the fused step's
#   breakdown (bench/fused_breakdown.py: per-phase latency measured); then (4) starts the web app on CUDA in a process
#   session of its own (setsid: it outlives the call) for 10 minutes of real-time autonomy and 2 x 1 minute as fast as
#   possible (at the app's GIL switch interval, then at 1 ms), and follows its log until the call's END_S.
# MINI=1 stops after (3) without the liver-fine rows (about 250 s); MINI=1 APP_MIN=10 then goes on to (4), skipping (2)
#   (about 250 s + the app's 12-13 minutes over two calls); BRIEF=1 fewer rows; APP_MIN=0 no app.
# APP_INLINE=1 runs the app in the bench call instead, for APP_MIN minutes (within END_S).
# app (APP_INLINE=1 APP_MIN=N): only section (4), on a warm machine (export PYTHONPATH=/tmp/site first).
# collect: waits for the app to finish (at most COLLECT_S), then copies its log and samples to $OUT.
# $OUT: coarse.txt, breakdown.txt/.json, grasp.txt, app.log, app_cuda.json (call 2; a partial copy in call 1).
# Dry run on the CPU: GPU10_DEVICE=cpu OUT=/tmp/g10 bash bench/gpu_session10.sh bench; ... collect
set -u
MODE=${1:-bench}
if [[ ${MINI:-0} == 1 ]]; then BRIEF=1; APP_MIN=${APP_MIN:-0}; fi  # MINI=1 (about 250 s): no liver-fine rows, no breakdown, no app unless APP_MIN
DEV=${GPU10_DEVICE:-cuda}
OUT=${OUT:-/tmp/gpu10_out}
APP_DIR=/tmp/app10
START=$(date +%s)
el() { echo $(( $(date +%s) - START )); }
source bench/gpu_env.sh
if [[ $DEV != cpu ]]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl_app/*.whl \
    2>/dev/null || true
  LANES=(96 112 128 144 160 192); M=300; BM=300; APP=(--minutes "${APP_MIN:-10}" --fast-minutes "${APP_FAST_MIN:-1}" --fast-switch-ms 0 1)
  BD=(--scenes liver/auto liver-fine/auto --schedules fused_shared_fast fused_shared_fast:128 --rollouts 300)
  GR=(--fine --scenarios liver_1 liver_4 --repeats 1); END_S=${END_S:-575}; COLLECT_S=${COLLECT_S:-560}
  if [[ ${BRIEF:-0} == 1 ]]; then  # little device time: fewer rows
    LANES=(128); BD=(--scenes liver/auto liver-fine/auto --schedules fused_shared_fast --rollouts 300 --reps 15)
    GR=(--fine --scenarios liver_1 --repeats 1)
  fi
else
  LANES=(); M=2; BM=2; APP=(--minutes 0.3 --fast-minutes 0.2 --fast-switch-ms 0 1 --sample-s 5 --settle-s 5)
  BD=(--scenes patch --schedules serial --rollouts 2 --reps 1)
  GR=(--scenarios liver_1 --candidates 2 --repeats 1); END_S=${END_S:-100}; COLLECT_S=${COLLECT_S:-120}
  export PYTHONPATH=$PWD
fi
if [[ $MODE == bench || $MODE == app ]]; then  # app: section (4) alone, on a machine warm from an earlier call
if [[ $MODE == bench ]]; then
  if [[ $DEV != cpu ]]; then
    echo "=== 0. CUDA tests: the screened strain peaks, the fused step's epilogue, the grasp servo's graph ($(el)s)"
    timeout --kill-after=10 120 python3 -m pytest -q -p no:cacheprovider -rs \
      "tests/test_peaks.py::test_screened_strain_peaks_are_the_unscreened_ones_on_cuda" \
      "tests/test_peaks.py::test_fused_step_epilogue_writes_the_world_peaks_on_cuda" \
      "tests/test_peaks.py::test_world_peaks_match_the_diagnostics_path_on_cuda" \
      "tests/test_grasp.py::test_the_servo_replayed_from_a_cuda_graph_scores_as_plain_launches" \
      "tests/test_points.py::test_fused_step_epilogue_writes_the_embedded_points_on_cuda" \
      "tests/test_mppi.py::test_cuda_graph_replay_matches_eager_on_cuda" 2>&1 \
      | tee "$OUT/pytest.txt" | tail -n 4
  fi
  echo "=== 1. coarse liver, M = $M: lanes per world ($(el)s)"
  SCH=(); for b in "${LANES[@]}"; do SCH+=("fused_shared_fast:$b"); done
  [[ $DEV != cpu ]] && SCH+=(fused_shared_fast) || SCH=(serial)
  timeout --kill-after=10 150 python3 -m bench.bench_mppi --device "$DEV" --scenes liver/auto --schedules "${SCH[@]}" \
    --modes mppi $([[ ${BRIEF:-0} == 1 ]] || echo sim) --rollouts "$M" --out "$OUT/coarse.json" 2>&1 | grep -v Warning | tee "$OUT/coarse.txt" | grep '^| liver'
  echo "=== 1b. the same with the strain peaks screened in float32 (sessions 10-12's CUDA default) ($(el)s)"
  [[ $DEV != cpu ]] && SCH2=(fused_shared_fast:128 fused_shared_fast) || SCH2=(serial)
  timeout --kill-after=10 60 python3 -m bench.bench_mppi --device "$DEV" --scenes liver/auto \
    $([[ ${MINI:-0} == 1 ]] || echo liver-fine/auto) --schedules "${SCH2[@]}" --modes mppi --rollouts "$M" --peaks-screened --out "$OUT/screened.json" 2>&1 \
    | grep -v Warning | tee "$OUT/screened.txt" | grep '^| liver'
  [[ ${MINI:-0} == 1 ]] || timeout --kill-after=10 60 python3 -m bench.bench_mppi --device "$DEV" --scenes liver-fine/auto \
    --schedules "${SCH2[@]}" --modes mppi --rollouts "$M" --out "$OUT/fine.json" 2>&1 \
    | grep -v Warning | tee "$OUT/fine.txt" | grep '^| liver'
  echo "=== 3. grasp selection on liver-fine, its phases ($(el)s)"
  timeout --signal=INT --kill-after=10 120 python3 -m bench.bench_grasp --device "$DEV" "${GR[@]}" 2>&1 \
    | grep -v Warning | tee "$OUT/grasp.txt" | tail -n 10
  if [[ $DEV != cpu ]]; then  # a quarter of the GPU budget: what the 2 s would cost
    timeout --signal=INT --kill-after=10 60 python3 -m bench.bench_grasp --device "$DEV" --fine --scenarios liver_1 \
      --repeats 1 --candidates 64 --local-candidates 16 --refine 4 2>&1 | grep -v Warning | tee "$OUT/grasp_quarter.txt" \
      | tail -n 6
  fi
  if [[ ${MINI:-0} == 1 && ${APP_MIN:-10} == 0 ]]; then echo "=== done, MINI ($(el)s)"; exit 0; fi
  if [[ ${MINI:-0} != 1 ]]; then
    echo "=== 3b. identification's replay: E in worlds, E with a region in copies of one world ($(el)s)"
    [[ $DEV != cpu ]] && IDS=(liver liver-fine) || IDS=(patch)
    timeout --signal=INT --kill-after=10 90 python3 -m bench.bench_identify --device "$DEV" --scenes "${IDS[@]}" \
      --threads 1 --repeats 3 2>&1 | grep -v Warning | tee "$OUT/identify.txt" | tail -n 12
    echo "=== 2. the fused step's breakdown ($(el)s)"
    timeout --kill-after=10 150 python3 -m bench.fused_breakdown --device "$DEV" "${BD[@]}" --out "$OUT/breakdown.json" \
      2>&1 | grep -v Warning | tee "$OUT/breakdown.txt" | grep '^|'
  fi
fi
  if [[ ${APP_MIN:-10} == 0 ]]; then echo "=== done, no app run ($(el)s)"; exit 0; fi
  rm -rf "$APP_DIR"; mkdir -p "$APP_DIR"
  if [[ ${APP_INLINE:-0} == 1 ]]; then  # a short app run in this call (too little device time for 10 minutes)
    echo "=== 4. the app on $DEV, in this call, until ${END_S}s ($(el)s)"
    timeout --signal=INT --kill-after=15 "$(( END_S - $(el) ))" python3 -m bench.app_cuda --device "$DEV" "${APP[@]}" \
      --out "$APP_DIR/app_cuda.json" > "$APP_DIR/app.log" 2>&1 < /dev/null
    grep -v Warning "$APP_DIR/app.log" | tail -n 14
    cp "$APP_DIR/app.log" "$APP_DIR/app_cuda.json" "$OUT/" 2>/dev/null || true
    echo "=== done ($(el)s)"; exit 0
  fi
  echo "=== 4. the app on $DEV, in a session of its own ($(el)s)"
  setsid nohup python3 -m bench.app_cuda --device "$DEV" "${APP[@]}" --out "$APP_DIR/app_cuda.json" \
    > "$APP_DIR/app.log" 2>&1 < /dev/null &
  echo $! > "$APP_DIR/pid"
  while (( $(el) < END_S )) && kill -0 "$(cat "$APP_DIR/pid")" 2>/dev/null; do sleep 15; tail -n 1 "$APP_DIR/app.log"; done
else
  echo "=== the app: waiting for it to finish ($(el)s)"
  while (( $(el) < COLLECT_S )) && kill -0 "$(cat "$APP_DIR/pid" 2>/dev/null || echo 0)" 2>/dev/null; do
    sleep 10
  done
  kill -0 "$(cat "$APP_DIR/pid" 2>/dev/null || echo 0)" 2>/dev/null && echo "app still running at $(el)s: partial results"
  grep -v Warning "$APP_DIR/app.log" | tail -n 14
fi
cp "$APP_DIR/app.log" "$APP_DIR/app_cuda.json" "$OUT/" 2>/dev/null || true
echo "=== done ($(el)s)"
