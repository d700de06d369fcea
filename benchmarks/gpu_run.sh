#!/usr/bin/env bash
# The GPU runs behind the figures in docs/ and results/ (one GPU, float32 unless a step says
# otherwise; matmuls at full precision through the CLI). Usage:
#
#     benchmarks/gpu_run.sh OUTDIR STEP [STEP ...]
#
# Steps (each writes OUTDIR/<step>/ and OUTDIR/<step>.log; timings go to OUTDIR/timings.txt):
#   tune          configs/tune_paper_ds.yaml (Adam) and configs/tune_paper_ds_random.yaml
#                 (random search, same budget), both in the background; `wait_tune` joins them,
#                 or stops them (SIGTERM) TUNE_DEADLINE_S seconds after this script started:
#                 each writes its checkpoint every iteration, so the same step on the same
#                 OUTDIR resumes them in a later call; `tune_adam`, `tune_random` start one;
#                 TUNE_CFG=tune_paper_ds_mu runs their mu variants instead (configs/README.md:
#                 the same two configs with mu among the tuned parameters)
#   sweeps        configs/alpha_beta_grid.yaml, configs/robustness.yaml
#   grad_check    sweeps/grad_check.py on 42 sagittal pushes, float64
#   paper_ds      configs/paper_ds.yaml killed (-9) after its first chunk, then resumed
#   tune_check    cam-push region on configs/region_tune_check.yaml, paper vs tuned design
#                 ($TUNED, default results/tuning/paper_ds/tuned.yaml); the two halves are
#                 also the steps tune_check_paper, tune_check_tuned; tune_check_random checks
#                 OUTDIR/tune_random/tuned.yaml the same way
#   nb03_field    notebook 03's sections 1-2 (float64), headless, in the background: writes
#                 results/tuning/gradient_field/ and OUTDIR/figures/; `wait_bg` joins it
#   bench_rollout bench_region bench_grad bench_qp   benchmarks/*_bench.py (bench_qp: ADMM and
#                 interior-point rows, both with 4 active-set corrections of the polish)
#   bench_profile the time of each stage of a CAM-on tick (benchmarks/profile_bench.py), batch
#                 4096
#   bench_region_refined  the CAM-on map with the wrench QP's inverse plus one refinement step
#                 (qp.ADMMSettings.linear_solver="inverse_refined", the controller's default,
#                 so bench_region's CAM-on map is the same program)
#   bench_region_inverse  the CAM-on map with the wrench QP's plain inverse
#   bench_grad_1 bench_grad_8   bench_grad's one- and eight-tangent programs as two processes
#                 (the primal is timed in both; GRAD_STEPS, default 1000)
#   bench_region_1round   the map as one round of 72 x 129 rollouts (--rounds 1 --batch auto)
#   bench_region_cholesky the map (CAM off, then on) with the wrench QP's Cholesky solves
#   bench_rollout_solvers CAM-on closed loop at 4096 with each of the wrench QP's linear solvers
#                 (inverse, inverse_refined, cholesky) against one bare run
#   bench_region_cam  bench_region's CAM-on map alone
#   bench_region_nofreeze  the CAM-on map with --no-freeze-qps-after-fall (fallen rollouts'
#                 QPs keep solving, as they do outside maps)
#   bench_region_ci bench_rollout_ci   the CAM-on map, and the CAM-on closed loop at 4096 (also
#                 with the controller's settings, one process each), with the QPs' ADMM
#                 termination checks every 5 iterations instead of 25 ($CI_ARGS)
#   bench_qp_unroll  float32 ADMM and IPM rows at B = 4096, 16384 with qp.QPSettings.unroll off
#                 and on (the fixed-count inner loops as straight-line code), no jaxopt
#   bench_rollout_unroll bench_region_unroll bench_region_loops   the CAM-on closed loop at 4096
#                 with the QPs' inner loops as loops (--no-qp-unroll) and unrolled (--qp-unroll,
#                 the default on a GPU), one process each; the CAM-on map
#                 unrolled, and with loops
#   bench_region_cmdbuf bench_rollout_cmdbuf bench_profile_cmdbuf   the CAM-on map, the CAM-on
#                 closed loop at 4096 and the stage profile with XLA's command buffers (CUDA
#                 graphs) extended to while loops and conditionals ($CMDBUF_FLAGS): the
#                 controller's early-exit loops then run on the device, without a host round
#                 trip per iteration
#   bench_grad_1_contact bench_grad_8_contact   bench_grad's one- and eight-tangent programs
#                 with the constraint solve's implicit tangents (RolloutConfig.contact_tangents=
#                 "implicit", the default), then with
#                 MJX's unrolled ones, one process each
#   bench_rollout_pushed  the CAM-on closed loop at 1024, 4096, 8192, 16384 (a pushed batch),
#                 one process
#   bench_region_nocam    bench_region's CAM-off map alone
#   bench_qp_ipm_cap  float32 IPM rows at B = 4096, 16384 with qp.IPMSettings.max_iter 40 (the
#                 default), 20 and 14, beside jaxopt's BoxOSQP (lu) in the same process
#   bench_qp_polish_after  float32 IPM rows at B = 4096, 16384, 65536 with
#                 qp.IPMSettings.polish_after 10 (the default: polish after 10 steps, the rest
#                 resume), 8 and none (one phase to convergence), beside jaxopt's BoxOSQP (lu)
#                 in the same process
#   bench_qp_batch  float32 IPM rows at B = 4096, 16384, 65536 (QP_BATCHES): jit(vmap(solve_qp))
#                 beside jit(solve_qp_batch) with its defaults (QP_ENTRIES, qp_bench.py
#                 --our-entry), and jaxopt's BoxOSQP (lu), one process
#   probe_qp_split  solve_qp_batch with and without its correction stage, first passes of 6-8
#                 steps, correction / tail trips of B/8 - B/64, and the first pass alone with
#                 how many problems it leaves (benchmarks/qp_probe.py --parts split,
#                 B = 65536, float32), one process
#   probe_qp_first  the first pass's steps in the primal (the default) or dual form, its first
#                 polish solve (LU, the IPM's m x m Schur complement or its n x n gathered
#                 rows), its steps' predictor / corrector refinements and the stage's and
#                 tail's trips: the first pass alone and solve_qp_batch, the defaults against
#                 other first passes (qp_probe.py FIRSTS / FIRST_BATCHES; --parts first,
#                 B = 65536, float32), one process; both sizes about 5 min on an H100 (18
#                 compiles of 20-28 s): QP_SIZES=12x24 (or 15x30) runs one, into
#                 OUTDIR/qp_first_<sizes>.json
#
# Every step's outputs except sweep chunk files are also packed into $OUT/all.tgz (when $OUT is
# set, as on the lent device) after each step and every 60 s, so a run cut short still returns.
set -u
R=${1:?usage: gpu_run.sh OUTDIR STEP...}
shift
mkdir -p "$R"
export CAM_PUSH_PRECISION=${CAM_PUSH_PRECISION:-float32}
export XLA_PYTHON_CLIENT_PREALLOCATE=false # several processes may share the GPU
export JAX_DEFAULT_MATMUL_PRECISION=highest # scripts outside the CLI too (no TF32)
CP=${CP:-"python3 -m cam_push.cli"}
# XLA's default command buffer types plus WHILE and CONDITIONAL (the *_cmdbuf steps)
CMDBUF_FLAGS=${CMDBUF_FLAGS:-"--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"}
# The QPs' termination checks of the *_ci steps (qp.ADMMSettings.check_interval; the
# controller's: 25)
CI_ARGS=${CI_ARGS:-"--wrench-check-interval 5 --motion-check-interval 5"}

stamp() { date +%s.%N; }
note() { echo "[$(date +%T)] $*" | tee -a "$R/timings.txt"; }
pack() {
  [ -n "${OUT:-}" ] || return 0
  tar czf "$OUT/.all.$BASHPID.tgz" -C "$(dirname "$R")" --exclude=chunks "$(basename "$R")" 2>/dev/null &&
    mv "$OUT/.all.$BASHPID.tgz" "$OUT/all.tgz"
}
timed() { # name, command...: run it, log its wall time and exit status
  local name=$1
  shift
  local t0
  t0=$(stamp)
  "$@" >"$R/$name.log" 2>&1
  local rc=$?
  note "$name: rc $rc, $(awk "BEGIN{printf \"%.1f\", $(stamp) - $t0}") s wall"
  pack
  return $rc
}

step_tune() {
  step_tune_adam
  step_tune_random
}
# The tuning configs of TUNE_CFG: tune_paper_ds (the files) or tune_paper_ds_mu (the same
# files with mu among the tuned parameters: configs/README.md, "tune").
PARAMS_MU="params=[alpha_x, alpha_y, alpha_z, beta_x, beta_y, beta_z, kp, ql, qp, ka, mu]"
tune_args() { # tune_args adam|random
  local file="configs/tune_paper_ds.yaml"
  [ "$1" = random ] && file="configs/tune_paper_ds_random.yaml"
  case "${TUNE_CFG:-tune_paper_ds}" in
  tune_paper_ds) TUNE_ARGS=("$file") ;;
  tune_paper_ds_mu)
    if [ "$1" = random ]; then
      TUNE_ARGS=("$file" --set name=paper_ds_mu_random --set "$PARAMS_MU"
        --set budget_rollouts=10944)
    else
      TUNE_ARGS=("$file" --set name=paper_ds_mu --set "$PARAMS_MU")
    fi
    ;;
  *)
    echo "gpu_run.sh: TUNE_CFG must be tune_paper_ds or tune_paper_ds_mu, got $TUNE_CFG" >&2
    return 2
    ;;
  esac
}
step_tune_adam() {
  note "tune_adam: start (background)"
  tune_args adam || return 2
  (timed tune_adam $CP tune "${TUNE_ARGS[@]}" --out "$R/tune_adam") &
  TUNE_PIDS="${TUNE_PIDS:-} $!"
}
step_tune_random() {
  note "tune_random: start (background)"
  tune_args random || return 2
  (timed tune_random $CP tune "${TUNE_ARGS[@]}" --out "$R/tune_random") &
  TUNE_PIDS="${TUNE_PIDS:-} $!"
}
step_wait_tune() {
  [ -n "${TUNE_PIDS:-}" ] || return 0
  local deadline=${TUNE_DEADLINE_S:-}
  while [ -n "$deadline" ] && kill -0 $TUNE_PIDS 2>/dev/null; do
    if [ "$SECONDS" -ge "$deadline" ]; then
      note "tune: deadline ${deadline} s reached, stopping (resumable from the checkpoints)"
      pkill -TERM -f "cam_push.cli tune" 2>/dev/null
      break
    fi
    sleep 2
  done
  wait $TUNE_PIDS
}
step_nb03_field() {
  note "nb03_field: start (background)"
  (CAM_PUSH_PRECISION=float64 CAM_PUSH_FIGURES_DIR="$R/figures" timed nb03_field \
    python3 notebooks/run_headless.py notebooks/03_gradients_and_tuning.ipynb --stop-before "## 3." &&
    cp -r results/tuning/gradient_field "$R/") &
  BG_PIDS="${BG_PIDS:-} $!"
}
step_wait_bg() { [ -n "${BG_PIDS:-}" ] && wait $BG_PIDS; }
step_sweeps() {
  timed alpha_beta $CP sweep configs/alpha_beta_grid.yaml --out "$R/alpha_beta"
  timed robustness $CP sweep configs/robustness.yaml --out "$R/robustness"
}
step_grad_check() {
  CAM_PUSH_PRECISION=float64 timed grad_check python3 sweeps/grad_check.py configs/grad.yaml \
    --directions 0,15,30,45,135,150,165,180,195,210,225,315,330,345 --impulses 14,16,18 \
    --out "$R/grad_check"
}
step_paper_ds() {
  local t0 pid
  t0=$(stamp)
  $CP sweep configs/paper_ds.yaml --out "$R/paper_ds" >"$R/paper_ds_run1.log" 2>&1 &
  pid=$!
  # kill -9 as soon as the first chunk file is on disk (a crash mid-run)
  while kill -0 $pid 2>/dev/null; do
    if compgen -G "$R/paper_ds/chunks/*.parquet" >/dev/null; then
      sleep 1
      kill -9 $pid
      break
    fi
    sleep 0.5
  done
  wait $pid 2>/dev/null
  note "paper_ds run 1: killed after $(awk "BEGIN{printf \"%.1f\", $(stamp) - $t0}") s with $(ls "$R/paper_ds/chunks" | wc -l) chunk file(s)"
  timed paper_ds_run2 $CP sweep configs/paper_ds.yaml --out "$R/paper_ds"
}
step_tune_check() {
  step_tune_check_paper
  step_tune_check_tuned
}
step_tune_check_paper() {
  timed tune_check_paper $CP region configs/region_tune_check.yaml --out "$R/tune_check_paper"
}
step_tune_check_tuned() {
  python3 sweeps/tuned_region.py "${TUNED:-results/tuning/paper_ds/tuned.yaml}" \
    configs/region_tune_check.yaml --out "$R/tune_check_tuned.yaml" &&
    timed tune_check_tuned $CP region "$R/tune_check_tuned.yaml" --out "$R/tune_check_tuned"
}
step_tune_check_random() { # the random-search baseline's result on the same independent check
  python3 sweeps/tuned_region.py "$R/tune_random/tuned.yaml" configs/region_tune_check.yaml \
    --out "$R/tune_check_random.yaml" &&
    timed tune_check_random $CP region "$R/tune_check_random.yaml" --out "$R/tune_check_random"
}
step_bench_rollout() {
  timed bench_rollout python3 benchmarks/rollout_bench.py --batch 1024,4096,16384 --steps 500 \
    --json "$R/bench_rollout.json"
  timed bench_rollout_cam python3 benchmarks/rollout_bench.py --batch 4096,16384 --steps 500 --cam \
    --json "$R/bench_rollout_cam.json"
}
step_bench_rollout_solvers() { # the wrench QP's linear solvers, CAM on, batch 4096, one process
  timed bench_rollout_cam_solvers python3 benchmarks/rollout_bench.py --batch 4096 --steps 500 --cam \
    --wrench-linear-solver inverse,inverse_refined,cholesky \
    --json "$R/bench_rollout_cam_solvers.json"
}
step_bench_region_refined() { # the CAM-on map with the wrench QP's refined inverse
  timed bench_region_cam_inverse_refined python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 \
    --horizon 3.0 --batch 4096 --cam --wrench-linear-solver inverse_refined \
    --json "$R/bench_region_cam_inverse_refined.json"
}
step_bench_region_inverse() { # the CAM-on map with the wrench QP's plain inverse
  timed bench_region_cam_inverse python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 \
    --horizon 3.0 --batch 4096 --cam --wrench-linear-solver inverse \
    --json "$R/bench_region_cam_inverse.json"
}
step_bench_region_cmdbuf() { # the CAM-on map, command buffers for loops and conditionals
  XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF_FLAGS" timed bench_region_cam_cmdbuf python3 benchmarks/region_bench.py \
    --directions 72 --resolution 0.5 --horizon 3.0 --batch 4096 --cam \
    --json "$R/bench_region_cam_cmdbuf.json"
}
step_bench_rollout_cmdbuf() {
  XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF_FLAGS" timed bench_rollout_cam_cmdbuf python3 benchmarks/rollout_bench.py \
    --batch 4096 --steps 500 --cam --json "$R/bench_rollout_cam_cmdbuf.json"
}
step_bench_profile_cmdbuf() {
  XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF_FLAGS" timed bench_profile_cmdbuf python3 benchmarks/profile_bench.py \
    --batch 4096 --reps 100 --json "$R/bench_profile_cmdbuf.json"
}
step_bench_profile() { # where a CAM-on tick's time goes, stage by stage, batch 4096
  timed bench_profile python3 benchmarks/profile_bench.py --batch 4096 --reps 100 --json "$R/bench_profile.json"
}
step_bench_region() {
  timed bench_region python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 --horizon 3.0 \
    --batch 4096 --json "$R/bench_region.json"
  step_bench_region_cam
}
step_bench_region_cam() {
  timed bench_region_cam python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 --horizon 3.0 \
    --batch 4096 --cam --json "$R/bench_region_cam.json"
}
step_bench_region_nofreeze() { # the CAM-on map with fallen rollouts' QPs still solving
  timed bench_region_cam_nofreeze python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 \
    --horizon 3.0 --batch 4096 --cam --no-freeze-qps-after-fall \
    --json "$R/bench_region_cam_nofreeze.json"
}
step_bench_region_ci() { # the CAM-on map with the QPs' termination checks of $CI_ARGS
  # shellcheck disable=SC2086 # CI_ARGS is a list of options
  timed bench_region_cam_ci python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 --horizon 3.0 \
    --batch 4096 --cam $CI_ARGS --json "$R/bench_region_cam_ci.json"
}
step_bench_rollout_ci() { # the CAM-on closed loop at 4096, the controller's checks and $CI_ARGS
  timed bench_rollout_cam_ci_default python3 benchmarks/rollout_bench.py --batch 4096 --steps 500 --cam \
    --json "$R/bench_rollout_cam_ci_default.json"
  # shellcheck disable=SC2086
  timed bench_rollout_cam_ci python3 benchmarks/rollout_bench.py --batch 4096 --steps 500 --cam $CI_ARGS \
    --json "$R/bench_rollout_cam_ci.json"
}
step_bench_qp_unroll() { # our solver's inner loops as loops and unrolled, same call
  timed bench_qp_unroll python3 benchmarks/qp_bench.py --sizes 12x24,15x30 --dtype float32 \
    --batch 4096,16384 --reps 3 --budget 1 --no-jaxopt --no-cpu-solvers \
    --refs .whl/qp_refs.npz --our-methods admm,ipm --our-active-set-iter 4 --our-unroll 0,1 \
    --json "$R/qp_unroll.json"
}
step_bench_rollout_unroll() { # the CAM-on closed loop at 4096, the QPs' loops and unrolled
  timed bench_rollout_cam_loops python3 benchmarks/rollout_bench.py --batch 4096 --steps 500 --cam --no-qp-unroll \
    --json "$R/bench_rollout_cam_loops.json"
  timed bench_rollout_cam_unroll python3 benchmarks/rollout_bench.py --batch 4096 --steps 500 --cam --qp-unroll \
    --json "$R/bench_rollout_cam_unroll.json"
}
step_bench_region_unroll() { # the CAM-on map with both QPs' inner loops unrolled
  timed bench_region_cam_unroll python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 \
    --horizon 3.0 --batch 4096 --cam --qp-unroll --json "$R/bench_region_cam_unroll.json"
}
step_bench_region_loops() { # the CAM-on map with both QPs' inner loops as loops
  timed bench_region_cam_loops python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 \
    --horizon 3.0 --batch 4096 --cam --no-qp-unroll --json "$R/bench_region_cam_loops.json"
}
step_bench_region_cholesky() { # the map with the wrench QP's Cholesky solves, CAM off and on
  timed bench_region_cholesky python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 --horizon 3.0 \
    --batch 4096 --wrench-linear-solver cholesky --json "$R/bench_region_cholesky.json"
  timed bench_region_cam_cholesky python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 \
    --horizon 3.0 --batch 4096 --cam --wrench-linear-solver cholesky \
    --json "$R/bench_region_cam_cholesky.json"
}
step_bench_region_1round() {
  timed bench_region_1round python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 --horizon 3.0 \
    --rounds 1 --batch auto --json "$R/bench_region_1round.json"
}
step_bench_grad() {
  timed bench_grad python3 benchmarks/grad_bench.py --batch 4096 --steps 1000 --tangents 1,8 \
    --json "$R/bench_grad.json"
}
step_bench_grad_1() { # bench_grad in two processes, so that a call cut short keeps the first
  timed bench_grad_1 python3 benchmarks/grad_bench.py --batch 4096 --steps ${GRAD_STEPS:-1000} --tangents 1 \
    --json "$R/bench_grad_1.json"
}
step_bench_grad_8() {
  timed bench_grad_8 python3 benchmarks/grad_bench.py --batch 4096 --steps ${GRAD_STEPS:-1000} --tangents 8 \
    --json "$R/bench_grad_8.json"
}
step_bench_grad_1_contact() {
  timed bench_grad_1_contact python3 benchmarks/grad_bench.py --batch 4096 --steps ${GRAD_STEPS:-1000} \
    --tangents 1 --contact-tangents implicit,unrolled --json "$R/bench_grad_1_contact.json"
}
step_bench_grad_8_contact() { # the constraint solve's tangents: implicit, then unrolled
  timed bench_grad_8_contact python3 benchmarks/grad_bench.py --batch 4096 --steps ${GRAD_STEPS:-1000} \
    --tangents 8 --contact-tangents implicit,unrolled --json "$R/bench_grad_8_contact.json"
}
step_bench_rollout_pushed() { # the CAM-on closed loop at the batches of docs/performance.md, pushed
  timed bench_rollout_pushed python3 benchmarks/rollout_bench.py --batch 1024,4096,8192,16384 --steps 500 --cam \
    --json "$R/bench_rollout_pushed.json"
}
step_bench_region_nocam() { # the CAM-off map
  timed bench_region python3 benchmarks/region_bench.py --directions 72 --resolution 0.5 --horizon 3.0 \
    --batch 4096 --json "$R/bench_region.json"
}
step_bench_qp_ipm_cap() { # the IPM's iteration cap: under vmap the slowest problem sets it
  timed bench_qp_ipm_cap python3 benchmarks/qp_bench.py --sizes 12x24,15x30 --dtype float32 \
    --batch 4096,16384 --reps 3 --budget 1 --jaxopt-variants lu --jaxopt-max-seconds 4 \
    --no-cpu-solvers --refs .whl/qp_refs.npz --our-methods ipm --our-active-set-iter 4 \
    --our-ipm-max-iter 40,20,14 --json "$R/qp_ipm_cap.json"
}
step_bench_qp_polish_after() { # the IPM's two phases: the polish cuts the slow tail
  timed bench_qp_polish_after python3 benchmarks/qp_bench.py --sizes 12x24,15x30 \
    --dtype float32 --batch 4096,16384,65536 --reps 3 --budget 1 --jaxopt-variants lu \
    --jaxopt-max-seconds 4 --no-cpu-solvers --refs .whl/qp_refs.npz --our-methods ipm \
    --our-active-set-iter 4 --our-ipm-polish-after 10,8,none --json "$R/qp_polish_after.json"
}
step_bench_qp_batch() { # solve_qp_batch: the first pass for all, the unsolved tail compacted
  timed bench_qp_batch python3 benchmarks/qp_bench.py --sizes 12x24,15x30 \
    --dtype float32 --batch "${QP_BATCHES:-4096,16384,65536}" --reps 3 --budget 1 \
    --jaxopt-variants lu --jaxopt-max-seconds 4 --no-cpu-solvers --refs .whl/qp_refs.npz \
    --our-methods ipm --our-active-set-iter 4 --our-entry "${QP_ENTRIES:-vmap,batch}" \
    --json "$R/qp_batch.json"
}
step_probe_qp_split() { # solve_qp_batch's correction stage against corrections for all
  timed probe_qp_split python3 benchmarks/qp_probe.py --parts split --batch 65536 --reps 3 \
    --refs .whl/qp_refs.npz --json "$R/qp_split.json"
}
step_probe_qp_first() { # the first pass's form, first solve and its steps' refinements
  timed probe_qp_first python3 benchmarks/qp_probe.py --parts first --batch 65536 --reps 3 \
    --refs .whl/qp_refs.npz ${QP_SIZES:+--sizes "$QP_SIZES"} \
    --json "$R/qp_first_${QP_SIZES:-all}.json"
}
step_bench_qp() {
  timed bench_qp python3 benchmarks/qp_bench.py --dtype float32,float64 --reps 5 --budget 3 \
    --jaxopt-max-seconds 4 --no-cpu-solvers --refs .whl/qp_refs.npz --json "$R/qp_gpu.json" \
    --our-methods admm,ipm --our-active-set-iter 4 \
    ${QP_ARGS:-} # e.g. QP_ARGS="--our-tols 1e-6,1e-4" (later options override earlier ones)
}

(while sleep 60; do pack; done) &
PACKER=$!
trap 'kill $PACKER 2>/dev/null' EXIT
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null ||
  echo "no nvidia-smi"; } >"$R/device.txt"
python3 -c "import jax; print(jax.__version__, jax.devices())" >>"$R/device.txt" 2>&1
note "device: $(head -1 "$R/device.txt")"
for s in "$@"; do
  note "step $s"
  "step_$s"
done
pack
note "done"
pack
