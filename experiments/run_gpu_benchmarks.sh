#!/usr/bin/env bash
# Every GPU number in few device calls (the device has JAX but not MuJoCo: carry .whl).
#   run(command="bash experiments/run_gpu_benchmarks.sh sim", carry=[".whl"])     # ~9 min
#   run(command="bash experiments/run_gpu_benchmarks.sh filter", carry=[".whl"])  # ~4 min
#   run(command="bash experiments/run_gpu_benchmarks.sh table", carry=[".whl"])   # <= 10 min
#   run(command="bash experiments/run_gpu_benchmarks.sh tune", carry=[".whl"])    # <= 10 min
# sim:    bench_sim float32 (1024/4096/16384) and float64 (1024/4096) MJX physics, and
#         bench_closed_loop (CPU baselines on 16 threads + the MJX engine at 2048 walkers);
# filter: bench_enkf (1024/16384) and bench_mpc --quick;
# table:  configs/table1_sim_large.toml with the MJX engine;
# tune:   bench_tune_walker (walker-tuning evaluations/s, MJX vs MuJoCo threads).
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
  # most telling first: the real walker in closed loop on MJX (float64), then physics alone
  timeout 240 python3 experiments/bench_closed_loop.py --walkers 16 --threads 16 \
    --mjx-walkers 2048 --duration 6 --chunk-seconds 2 --out "$OUT/bench_closed_loop_gpu.json" \
    2>&1 | quiet | tee "$OUT/bench_closed_loop.log"
  timeout 160 python3 experiments/bench_sim.py --gpu --timeout 140 2>&1 | quiet | tee "$OUT/bench_sim.log"
  cp experiments/results/bench_sim_gpu*.json "$OUT/" 2>/dev/null
  timeout 130 python3 experiments/bench_sim.py --gpu --x64 --walkers 1024 4096 --timeout 110 \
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
  timeout 420 python3 experiments/bench_tune_walker.py --stage robust --popsize 512 \
    --cpu-popsize 16 --rollouts 4 --duration 5 --threads 16 \
    --out "$OUT/bench_tune_walker_gpu.json" 2>&1 | quiet | tee "$OUT/bench_tune_walker.log"
  timeout 150 python3 experiments/bench_tune_walker.py --stage robust --popsize 2048 \
    --skip-cpu --rollouts 4 --duration 5 --out "$OUT/bench_tune_walker_gpu_8192.json" 2>&1 \
    | quiet | tee -a "$OUT/bench_tune_walker.log"
  ;;
*) echo "mode: sim, filter, table or tune, got $mode"; exit 2 ;;
esac
