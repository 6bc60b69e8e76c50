#!/usr/bin/env bash
# The GPU benchmark suite in one command, from the repository root, on a machine with an NVIDIA GPU:
#
#   bash bench/gpu_suite.sh                 # the default steps (below), about 9 minutes on an H100 or H200
#   bash bench/gpu_suite.sh mppi grasp      # only these steps
#   bash bench/gpu_suite.sh app             # the web app on CUDA for APP_MIN minutes (10 by default)
#   DEVICE=cpu bash bench/gpu_suite.sh      # dry run on the CPU with tiny sizes (checks the suite, measures nothing)
#
# Each step writes one table, named as the committed results are: $RESULTS/<what>/<card>-<commit>.md (the card as
# h100, h200 or cpuN, the commit of the tree), holding the command, the machine and the benchmark's output. Copy a
# table into bench/results/<what>/ to commit it. At the end: $OUT/suite.md (a summary, then every table),
# $OUT/suite.log (everything printed) and $OUT/results.tar.gz (the $RESULTS folder).
#
# Steps (a function step_NAME each; to add one, write a function below and name it in DEFAULT_STEPS or on the
# command line):
#   tests      the CUDA tests (fused schedule against the reference, graph replays, epilogue peaks and points,
#              the grasp servo's graph, the app's Session on the device)                         -> cuda_tests
#   mppi       time per MPPI iteration, liver-fine / liver / patch at M = 300, 700, 4096           -> mppi_iteration
#   grasp      grasp selection on liver-fine at the GPU budget                                      -> grasp_selection
#   identify   identification's replay and update on both livers                                    -> identification
#   breakdown  the fused step's time per step, substep, sweep and dependent colour phase           -> fused_breakdown
#   sim        simulator throughput, parallel and fused schedules                                   -> simulator_throughput
#   newton     ours against newton's XPBD and VBD (needs newton: .whl_newton)                       -> newton_comparison
#   startup    first-run compile against the warm start                                             -> startup
#   app        (on request) the web app on CUDA: mesh updates/s, memory over APP_MIN minutes (needs viser: .whl_app)
#                                                                                                   -> app_cuda
#   experiment (on request) the paper's protocol on CUDA (the patch with the paper's 50 seeds)      -> experiment
#   reach      (on request) the reach check, a target's reachable region and the grasp choice on user-like
#              tasks, timed (bench_reach)                                                           -> reach_and_choice
#   user_study (on request) the user-like task study on CUDA, liver-fine: the preselected grasp, the project's
#              choice, an oracle (tissue-mppi tasks --study; USER_STUDY_SUITES, USER_STUDY_COUNT, USER_STUDY_PROCESSES,
#              USER_STUDY_ORACLE, USER_STUDY_S)                                                       -> user_study
#   user_study_cpu (on request) the same on the coarse liver with the CPU controller, processes of one thread
#                                                                                                   -> user_study_cpu
#   user_study_project (on request) the project's runs of the study only (--strategies project: the preselected and
#              oracle runs use neither the check nor the choice; merge with bench/merge_user_study.py) -> user_study_project
#
# Settings (environment): DEVICE (cuda), OUT (/tmp/gpu_suite), RESULTS ($OUT/results), BUDGET_S (560: every step's
# timeout is cut from what is left of it), COMMIT (default: git's HEAD; give it where the machine's .git is stale),
# CARD (default: from nvidia-smi), APP_MIN (10), APP_FAST_MIN (0.5).
#
# The GPU machine of the device tool has no warp-lang and reaches no registry (see ../shared/tools/DEVICE.md):
#   here, once:  bash ../shared/tools/warp-device-kit.sh && bash bench/gpu_wheels.sh
#   call 1:      carry [".devkit/a"], command `bash .devkit/a/stage.sh`
#   call 2:      right after, carry [".devkit/b", ".whl", ".whl_newton"], timeout_s 600, command
#                `source .devkit/b/install.sh && RESULTS=/tmp/suite_results bash bench/gpu_suite.sh`
#   the app:     a later call on the warm machine, carry [".whl_app"] (it does not fit beside the kit), command
#                `export PYTHONPATH=/tmp/site && RESULTS=/tmp/suite_results bash bench/gpu_suite.sh app`
# (at most 8 files come back from $OUT: RESULTS outside $OUT leaves suite.md, suite.log and results.tar.gz there).
set -u
cd "$(dirname "$0")/.."
DEVICE=${DEVICE:-cuda}
OUT=${OUT:-/tmp/gpu_suite}
RESULTS=${RESULTS:-$OUT/results}
BUDGET_S=${BUDGET_S:-560}
DEFAULT_STEPS="tests mppi grasp identify breakdown sim newton startup"
START=$(date +%s)
mkdir -p "$OUT" "$RESULTS"
exec > >(tee -a "$OUT/suite.log") 2>&1
export PYTHONUNBUFFERED=1 TISSUE_MPPI_KERNEL_CACHE=${TISSUE_MPPI_KERNEL_CACHE:-/tmp/tissue-mppi-kernels}

# ------------------------------------------------------------------ setup: wheels, card, commit
if [[ $DEVICE != cpu ]]; then
  wheels=$(ls .whl/*.whl .whl_app/*.whl .whl_newton/*.whl 2>/dev/null || true)
  if [[ -n $wheels ]]; then  # a machine without the project's packages: the carried wheels into /tmp/site
    # shellcheck disable=SC2086
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site $wheels \
      || echo "warning: the wheel install failed"
    export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
  fi
  # Ray (bench/gpu_wheels.sh's .whl_ray): its first half staged in /tmp/kit by an earlier call, the second here
  [[ -f .whl_ray/a/ray.tar.xz.part.aa ]] && mkdir -p /tmp/kit && cp .whl_ray/a/ray.tar.xz.part.aa /tmp/kit/
  if [[ -f .whl_ray/b/ray.tar.xz.part.ab && -f /tmp/kit/ray.tar.xz.part.aa && ! -d /tmp/site/ray ]]; then
    mkdir -p /tmp/site && cat /tmp/kit/ray.tar.xz.part.aa .whl_ray/b/ray.tar.xz.part.ab | xz -d | tar -x -C /tmp/site \
      || echo "warning: the Ray install failed"
  fi
  GPU_NAME=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -n 1)
  MACHINE="$GPU_NAME, driver $(nvidia-smi --query-gpu=driver_version --format=csv,noheader 2>/dev/null | head -n 1)"
  CARD=${CARD:-$(grep -oiE "h100|h200|a100|l40s?|b200|gh200" <<<"$GPU_NAME" | head -n 1 | tr 'A-Z' 'a-z')}
  CARD=${CARD:-gpu}
else
  export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
  MACHINE="CPU, $(nproc) cores ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))"
  CARD=${CARD:-cpu$(nproc)}
fi
COMMIT=${COMMIT:-$(git rev-parse --short=7 HEAD 2>/dev/null || echo unknown)}
WARP=$(python3 -c "import warp; print(warp.__version__)" 2>/dev/null || echo "not importable")
echo "=== gpu_suite: $MACHINE; warp $WARP; card $CARD, code $COMMIT; device $DEVICE; budget ${BUDGET_S}s"

elapsed() { echo $(( $(date +%s) - START )); }
SUMMARY=()

# run_step WHAT TITLE SECONDS CMD...: run CMD under a timeout of SECONDS (at most what is left of the budget) and
# write $RESULTS/WHAT/CARD-COMMIT.md: the title, the command, the machine and the output (Warp's warnings left out).
run_step() {
  local what=$1 title=$2 budget=$3; shift 3
  local left=$(( BUDGET_S - $(elapsed) ))
  (( budget > left )) && budget=$left
  if (( budget < 10 )); then
    echo "=== $what: skipped (no time left)"; SUMMARY+=("| $what | skipped: no time left | - | - |"); return
  fi
  local file=$RESULTS/$what/$CARD-$COMMIT.md raw t0 rc
  mkdir -p "$RESULTS/$what"
  raw=$(mktemp)
  echo "=== $what (timeout ${budget}s, at $(elapsed)s): $*"
  t0=$(date +%s)
  timeout --signal=INT --kill-after=15 "$budget" "$@" 2>&1 | grep --line-buffered -v "Warning" | tee "$raw"
  rc=${PIPESTATUS[0]}
  local took=$(( $(date +%s) - t0 ))
  {
    echo "# $title: $CARD, code $COMMIT"
    echo
    echo "Command: \`$*\`"
    echo
    echo "Machine: $MACHINE; warp-lang $WARP. Run by \`bench/gpu_suite.sh\` on $(date -u +%F), ${took} s, exit status $rc."
    echo
    echo '```text'
    cat "$raw"
    echo '```'
  } > "$file"
  rm -f "$raw"
  SUMMARY+=("| $what | exit $rc | ${took} s | \`$what/$CARD-$COMMIT.md\` |")
  echo "=== $what: exit $rc in ${took}s -> $file"
}

skip_step() {  # skip_step WHAT WHY
  echo "=== $1: skipped ($2)"; SUMMARY+=("| $1 | skipped: $2 | - | - |")
}

# ------------------------------------------------------------------ the steps
step_tests() {
  if [[ $DEVICE == cpu ]]; then skip_step cuda_tests "no GPU in a dry run"; return; fi
  run_step cuda_tests "CUDA tests" 150 python3 -m pytest -q -p no:cacheprovider -rs \
    -k "on_cuda or in_a_cuda_graph or from_a_cuda_graph or (real_controller and cuda)" \
    tests/test_gpu_path.py tests/test_mppi.py tests/test_peaks.py tests/test_points.py tests/test_grasp.py \
    tests/test_session.py tests/test_control_experiment.py
}

step_mppi() {
  if [[ $DEVICE == cpu ]]; then
    run_step mppi_iteration "MPPI iteration" 120 python3 -m bench.bench_mppi --device cpu --scenes patch \
      --schedules serial --modes mppi --rollouts 2 --reps 1
  else
    run_step mppi_iteration "MPPI iteration" 150 python3 -m bench.bench_mppi --device "$DEVICE" \
      --scenes liver-fine/auto liver/auto patch --schedules fused_shared_fast --modes mppi --rollouts 300 700 4096 \
      --reps 50
  fi
}

step_grasp() {
  if [[ $DEVICE == cpu ]]; then
    run_step grasp_selection "Grasp selection" 120 python3 -m bench.bench_grasp --device cpu --scenarios liver_1 \
      --candidates 2 --local-candidates 2 --refine 1 --repeats 1
  else
    run_step grasp_selection "Grasp selection on liver-fine" 120 python3 -m bench.bench_grasp --device "$DEVICE" \
      --fine --repeats 1
  fi
}

step_identify() {
  if [[ $DEVICE == cpu ]]; then
    run_step identification "Identification's replay and update" 90 python3 -m bench.bench_identify --device cpu \
      --scenes patch --threads 1 --repeats 1
  else
    run_step identification "Identification's replay and update" 90 python3 -m bench.bench_identify \
      --device "$DEVICE" --scenes liver liver-fine --threads 1 --repeats 3
  fi
}

step_breakdown() {
  if [[ $DEVICE == cpu ]]; then
    run_step fused_breakdown "The fused step's breakdown" 120 python3 -m bench.fused_breakdown --device cpu \
      --scenes patch --schedules serial --rollouts 2 --reps 1
  else
    run_step fused_breakdown "The fused step's breakdown" 120 python3 -m bench.fused_breakdown --device "$DEVICE" \
      --scenes liver/auto liver-fine/auto --schedules fused_shared_fast --rollouts 300 --reps 15
  fi
}

step_sim() {
  if [[ $DEVICE == cpu ]]; then
    run_step simulator_throughput "Simulator throughput" 90 python3 -m bench.bench_sim --device cpu --scenes patch \
      --worlds 1 --min-time 0.1 --clock cpu
  else
    run_step simulator_throughput "Simulator throughput" 120 python3 -m bench.bench_sim --device "$DEVICE" \
      --schedule parallel,fused --min-time 0.5
  fi
}

step_newton() {
  if ! python3 -c "import newton" 2>/dev/null; then
    skip_step newton_comparison "newton is not installed (bash bench/gpu_wheels.sh makes .whl_newton)"; return
  fi
  if [[ $DEVICE == cpu ]]; then
    run_step newton_comparison "Ours against newton" 120 python3 -m bench.bench_newton --device cpu --worlds 1 \
      --seconds 0.2 --reps 1
  else
    run_step newton_comparison "Ours against newton" 150 python3 -m bench.bench_newton --device "$DEVICE" \
      --worlds 1 300 1000 --reps 10
  fi
}

step_startup() {
  if [[ $DEVICE == cpu ]]; then
    run_step startup "Start-up: first-run compile against the warm start" 150 python3 -m bench.bench_startup \
      --device cpu
  else
    run_step startup "Start-up: first-run compile against the warm start" 120 python3 -m bench.bench_startup \
      --device "$DEVICE" --modules sim.kernels,sim.solver_gpu,control.kernels
  fi
}

step_app() {
  if ! python3 -c "import viser" 2>/dev/null; then
    skip_step app_cuda "viser is not installed (carry .whl_app: bash bench/gpu_wheels.sh makes it)"; return
  fi
  local json=$RESULTS/app_cuda/$CARD-$COMMIT.json
  mkdir -p "$RESULTS/app_cuda"
  if [[ $DEVICE == cpu ]]; then
    run_step app_cuda "The web app" 120 python3 -m bench.app_cuda --device cpu --minutes 0.3 --fast-minutes 0.2 \
      --fast-switch-ms 0 --sample-s 5 --settle-s 5 --out "$json"
  else
    local min=${APP_MIN:-10} fast=${APP_FAST_MIN:-0.5}
    run_step app_cuda "The web app on CUDA" "$(python3 -c "print(int(60 * ($min + 2 * $fast) + 90))")" \
      python3 -m bench.app_cuda --device "$DEVICE" --minutes "$min" --fast-minutes "$fast" --fast-switch-ms 0 1 \
      --out "$json"
  fi
}

step_experiment() {
  local dir=$RESULTS/experiment/$CARD-$COMMIT
  if [[ $DEVICE == cpu ]]; then
    run_step experiment "The paper's protocol" 300 python3 -m app.cli experiment --device cpu --repeats 1 \
      --max-iterations 2 --plain-repeats 1 --rollout-sweep 16 --sweep-repeats 1 --no-liver --no-triangulation \
      --out-dir "$dir"
  else
    run_step experiment "The paper's protocol on CUDA" 300 python3 -m app.cli experiment --device "$DEVICE" \
      --repeats 50 --max-iterations 100 --plain-repeats 5 --rollout-sweep 300 500 700 --sweep-repeats 5 \
      --liver-repeats 5 --out-dir "$dir"
  fi
}

step_reach() {
  if [[ $DEVICE == cpu ]]; then
    run_step reach_and_choice "The reach check and the grasp choice on user-like tasks" 150 python3 -m bench.bench_reach \
      --device cpu --count 1
  else
    run_step reach_and_choice "The reach check and the grasp choice on user-like tasks, liver-fine" 150 \
      python3 -m bench.bench_reach --device "$DEVICE" --fine --count 8 --distribution near --batches
  fi
}

# the user-like task study (tissue-mppi tasks --study): the suites of USER_STUDY_SUITES (DISTRIBUTION:SEED, default
# "near:0 near:1") in parallel, USER_STUDY_COUNT tasks each, each with USER_STUDY_PROCESSES worker processes, into
# $RESULTS/user_study/CARD-COMMIT/<device>-<distribution>-s<seed>/ (runs.jsonl, report.md); --resume continues a suite
study_cmd() {  # study_cmd NAME FLAGS...: the command line of one suite
  echo "python3 -m app.cli tasks --study --quiet --resume --out-dir $RESULTS/user_study/$CARD-$COMMIT/$*"
}

study_suites() {  # study_suites DEVICE FLAGS...: every suite's command, in the background, then wait
  local dev=$1; shift
  local cmds="" suite
  for suite in ${USER_STUDY_SUITES:-near:0 near:1}; do
    cmds+="$(study_cmd "$dev-${suite%%:*}-s${suite##*:}" "$@" --distribution "${suite%%:*}" --seed "${suite##*:}") & "
  done
  echo "$cmds wait; cat $RESULTS/user_study/$CARD-$COMMIT/$dev-*/report.md"
}

step_user_study() {  # on CUDA, the fine liver
  local n=${USER_STUDY_COUNT:-20} p=${USER_STUDY_PROCESSES:-6} fine=--fine
  [[ $DEVICE == cpu ]] && n=1 p=1 fine=--no-fine
  local flags="--device $DEVICE $fine --count $n --processes $p ${USER_STUDY_ORACLE:---oracle-singles 10 --oracle-pairs 4}"
  run_step user_study "The user-like task study, $DEVICE $fine" "${USER_STUDY_S:-480}" \
    bash -c "$(study_suites "$DEVICE" $flags)"
}

step_user_study_cpu() {  # the coarse liver with the CPU controller, processes of one CPU thread each
  local n=${USER_STUDY_COUNT:-20} p=${USER_STUDY_PROCESSES:-7}
  [[ $DEVICE == cpu ]] && n=1 p=1
  local flags="--device cpu --count $n --processes $p ${USER_STUDY_ORACLE:---oracle-singles 10 --oracle-pairs 4}"
  run_step user_study_cpu "The user-like task study, the coarse liver on the CPU ($p processes of one thread per suite)" \
    "${USER_STUDY_S:-480}" env TISSUE_MPPI_CPU_THREADS=1 bash -c "$(study_suites cpu $flags)"
}

step_user_study_project() {  # the project's runs only, on CUDA the fine liver
  local n=${USER_STUDY_COUNT:-20} p=${USER_STUDY_PROCESSES:-7} fine=--fine
  [[ $DEVICE == cpu ]] && n=1 p=1 fine=--no-fine
  local flags="--device $DEVICE $fine --count $n --processes $p --strategies project"
  run_step user_study_project "The project's runs of the user-like task study, $DEVICE $fine" "${USER_STUDY_S:-300}" \
    bash -c "$(study_suites "$DEVICE" $flags)"
}

# ------------------------------------------------------------------ run them
STEPS=("$@")
(( ${#STEPS[@]} )) || read -ra STEPS <<<"$DEFAULT_STEPS"
for s in "${STEPS[@]}"; do
  if declare -F "step_$s" >/dev/null; then "step_$s"; else skip_step "$s" "no such step"; fi
done

{
  echo "# GPU suite: $CARD, code $COMMIT"
  echo
  echo "$MACHINE; warp-lang $WARP; device $DEVICE; $(elapsed) s in all. Tables: \`$RESULTS\`."
  echo
  echo "| step | result | time | table |"
  echo "| --- | --- | --- | --- |"
  printf '%s\n' "${SUMMARY[@]}"
  echo
  find "$RESULTS" -name "$CARD-$COMMIT.md" | sort | while read -r f; do cat "$f"; echo; done
} > "$OUT/suite.md"
tar -czf "$OUT/results.tar.gz" -C "$RESULTS" .
echo "=== done in $(elapsed)s: $OUT/suite.md, $OUT/results.tar.gz"
printf '%s\n' "${SUMMARY[@]}"
