#!/usr/bin/env bash
# Every GPU number in few device calls (the device has JAX but not MuJoCo: carry .whl).
#   run(command="bash experiments/run_gpu_benchmarks.sh sim", carry=[".whl"])     # <= 9 min
#   run(command="bash experiments/run_gpu_benchmarks.sh loop", carry=[".whl"])    # <= 10 min
#   run(command="bash experiments/run_gpu_benchmarks.sh filter", carry=[".whl"])  # ~4 min
#   run(command="bash experiments/run_gpu_benchmarks.sh table", carry=[".whl"])   # <= 10 min
#   run(command="bash experiments/run_gpu_benchmarks.sh tune", carry=[".whl"])    # <= 10 min
# sim:    bench_sim float32 and float64 MJX physics at 16384 / 1024 / 4096 walkers;
# loop:   bench_closed_loop: MPIP knee on 1 and 16 MuJoCo threads, then the MJX engine;
# filter: bench_enkf (1024/16384) and bench_mpc --quick;
# table:  configs/table1_sim_large.toml with the MJX engine;
# tune:   bench_tune_walker (walker-tuning evaluations/s, MJX vs MuJoCo threads); optional $2:
#         a time limit (s) for its first measurement only.
# Logs and result files land in $OUT (copied back into experiments/results/ by hand).
set -u
mode=${1:-sim}
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target /tmp/site .whl/mujoco-*.whl .whl/mujoco_mjx-*.whl .whl/myo_sim-*.whl \
  .whl/trimesh-*.whl .whl/glfw-*.whl .whl/pyopengl-*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 MPLBACKEND=Agg
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/gpu.txt"
python3 -c "import jax; print(jax.__version__, jax.devices())" | tee -a "$OUT/gpu.txt"
quiet() { grep -v -i -e warn -e "spec.compile" -e "^$"; }
case $mode in
sim)
  # physics alone (the stand-in human of bench_sim), float32 then float64; 16384 first, as it
  # is the one a shared time limit cut short on 2026-12-15
  timeout 250 python3 experiments/bench_sim.py --gpu --walkers 16384 1024 4096 --timeout 230 \
    2>&1 | quiet | tee "$OUT/bench_sim.log"
  cp experiments/results/bench_sim_gpu*.json "$OUT/" 2>/dev/null
  timeout 300 python3 experiments/bench_sim.py --gpu --x64 --walkers 16384 1024 4096 --timeout 280 \
    2>&1 | quiet | tee "$OUT/bench_sim_x64.log"
  cp experiments/results/bench_sim_gpu*.json "$OUT/" 2>/dev/null
  ;;
filter)
  timeout 150 python3 experiments/bench_enkf.py --batch 1024 16384 \
    --out "$OUT/bench_enkf_gpu.json" 2>&1 | quiet | tee "$OUT/bench_enkf.log"
  timeout 150 python3 experiments/bench_mpc.py --quick --out "$OUT/bench_mpc_gpu.json" 2>&1 \
    | quiet | tee "$OUT/bench_mpc.log"
  ;;
table)
  # optional $2: controllers as a TOML list, e.g. '["passive","reactive_ip","mpip_knee"]'
  ctrls=${2:-'["passive","quasi_passive","reactive_ip","mpip_knee","mpip_muscle","impedance"]'}
  timeout 570 python3 -m mpipjax.cli reproduce --config configs/table1_sim_large.toml \
    --set out_dir=\"$OUT/t1\" --set "controllers=$ctrls" 2>&1 | quiet | tee "$OUT/table1_large.log"
  rm -f "$OUT"/t1/demos.npz "$OUT"/t1/demos.json  # at most 8 files come back
  ;;
tune)
  # walker-tuning candidate evaluations/s: MJX on the GPU vs MuJoCo threads on the host
  timeout "${2:-420}" python3 experiments/bench_tune_walker.py --stage robust --popsize 512 \
    --cpu-popsize 16 --rollouts 4 --duration 5 --threads 16 \
    --out "$OUT/bench_tune_walker_gpu.json" 2>&1 | quiet | tee "$OUT/bench_tune_walker.log"
  [ -n "${2:-}" ] && exit 0  # a time limit given: the first measurement only
  timeout 150 python3 experiments/bench_tune_walker.py --stage robust --popsize 2048 \
    --skip-cpu --rollouts 4 --duration 5 --out "$OUT/bench_tune_walker_gpu_8192.json" 2>&1 \
    | quiet | tee -a "$OUT/bench_tune_walker.log"
  ;;
loop)
  # the real walker in closed loop: CPU rows (MPIP knee on 1 and 16 MuJoCo threads), then the
  # MJX engine (float64) for passive and MPIP knee; optional $2: time limit (s), $3: MJX walkers.
  # Rows are written as they finish. On an H100, 1024 walkers x 8 s take ~100 s per controller.
  timeout "${2:-560}" python3 experiments/bench_closed_loop.py --walkers 16 --threads 16 \
    --mjx-walkers ${3:-1024} --duration 8 --chunk-seconds 2 --out "$OUT/bench_closed_loop_gpu.json" \
    2>&1 | quiet | tee "$OUT/bench_closed_loop.log"
  ;;
*) echo "mode: sim, filter, table, tune or loop, got $mode"; exit 2 ;;
esac
