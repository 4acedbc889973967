#!/usr/bin/env bash
# One device call for every GPU number (the device has JAX but not MuJoCo: carry .whl).
#   run(command="bash experiments/run_gpu_benchmarks.sh", carry=[".whl"])
# Logs and result files land in $OUT (copied back into experiments/results/ by hand).
set -u
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target /tmp/site .whl/mujoco-*.whl .whl/mujoco_mjx-*.whl .whl/myo_sim-*.whl \
  .whl/trimesh-*.whl .whl/glfw-*.whl .whl/pyopengl-*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 MPLBACKEND=Agg
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/gpu.txt"
python3 -c "import jax; print(jax.__version__, jax.devices())" | tee -a "$OUT/gpu.txt"
timeout 150 python3 experiments/bench_enkf.py --batch 1024 16384 \
  --out "$OUT/bench_enkf_gpu.json" 2>&1 | grep -v -i warn | tee "$OUT/bench_enkf.log"
timeout 240 python3 experiments/bench_sim.py --gpu 2>&1 | grep -v -i warn | tee "$OUT/bench_sim.log"
cp experiments/results/bench_sim_gpu.* "$OUT/" 2>/dev/null
timeout 150 python3 experiments/bench_mpc.py --quick --out "$OUT/bench_mpc_gpu.json" 2>&1 \
  | grep -v -i warn | tee "$OUT/bench_mpc.log"
