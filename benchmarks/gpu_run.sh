#!/usr/bin/env bash
# The GPU measurements in one go (about ten minutes on one H100/H200):
#   1. adapt_step.py at the paper's sizes: 384x1408 target, 512x1024 source, ResNet-101, with the
#      per-part breakdown;
#   2. pretrain.py: pretraining throughput at 512x1024, global batch 6, ResNet-101, on one GPU and
#      on all GPUs (on a one-GPU machine both are the same single GPU); with several GPUs also
#      one process per GPU (--processes, jax.distributed on localhost) against one process;
#   3. (optional, SCALING=1) the image-size and replay-count sweeps of scaling.py on the GPU.
# JSON goes to $OUT when it is set (the device machine collects it from there), else to
# benchmarks/results/. Run from anywhere:  bash benchmarks/gpu_run.sh
set -euo pipefail

cd "$(dirname "$0")/.."
OUT_DIR="${OUT:-benchmarks/results}"
mkdir -p "$OUT_DIR"
PY="${PYTHON:-python}"

# --- environment ------------------------------------------------------------------------------
# The GPU machine may have no internet access, so nothing is installed when jax already sees a
# GPU and the project imports; pip runs only when one of them is missing (and then needs a wheel
# cache or network). The CUDA wheels are named jax[cuda13] in current jax releases (jax[cuda12]
# for CUDA 12 drivers); we pin them to the jax version already installed so that nothing else
# moves.
has_gpu() { "$PY" -c "import jax, sys; print(jax.devices()); sys.exit(jax.default_backend() != 'gpu')"; }
if ! "$PY" -c "import codeps_jax" 2>/dev/null; then
  echo "codeps_jax not importable: pip install -e . (needs network or a wheel cache)"
  "$PY" -m pip install -e .
fi
if ! has_gpu; then
  JAX_VERSION="$("$PY" -c 'import jax; print(jax.__version__)')"
  echo "jax sees no GPU: installing the CUDA wheels for jax ${JAX_VERSION} (needs network)"
  "$PY" -m pip install "jax[cuda13]==${JAX_VERSION}" || "$PY" -m pip install "jax[cuda12]==${JAX_VERSION}"
  has_gpu || { echo "still no GPU visible to jax; giving up" >&2; exit 1; }
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true

# XLA would otherwise reserve 75 % of GPU memory up front; growing on demand makes the reported
# peak (peak_bytes_in_use) and the memory seen by nvidia-smi agree.
export XLA_PYTHON_CLIENT_PREALLOCATE=false

# --- 1. per-frame adaptation cost at the paper's sizes (compile ~1-2 min, then 20 frames) -----
timeout 300 "$PY" benchmarks/adapt_step.py --encoder 101 --target-size 384,1408 \
  --source-size 512,1024 --iters 20 --json "$OUT_DIR/adapt_step_gpu.json" \
  || echo "adapt_step.py failed or timed out (rc $?)" >&2

# --- 2. pretraining throughput: one GPU, then all GPUs ----------------------------------------
NGPU="$("$PY" -c 'import jax; print(len(jax.devices()))')"
COUNTS="1"
# The global batch of 6 must split evenly: all GPUs when it does, else the largest count that does.
for n in 6 3 2; do
  if [ "$NGPU" -ge "$n" ]; then COUNTS="1,$n"; break; fi
done
if [ $((6 % NGPU)) -eq 0 ] && [ "$NGPU" -gt 1 ]; then COUNTS="1,all"; fi
timeout 240 "$PY" benchmarks/pretrain.py --encoder 101 --size 512,1024 --batch 6 --iters 10 \
  --devices "$COUNTS" --json "$OUT_DIR/pretrain_gpu.json" \
  || echo "pretrain.py failed or timed out (rc $?)" >&2

# --- 2b. several GPUs: the same global batch over one process per GPU (jax.distributed) -------
NPROC=0
for n in 6 3 2; do
  if [ "$NGPU" -ge "$n" ]; then NPROC="$n"; break; fi
done
if [ "$NPROC" -ge 2 ]; then
  timeout 300 "$PY" benchmarks/pretrain.py --encoder 101 --size 512,1024 --batch 6 --iters 10 \
    --processes "$NPROC" --json "$OUT_DIR/pretrain_processes_gpu.json" \
    || echo "pretrain.py --processes failed or timed out (rc $?)" >&2
fi

# --- 3. optional scaling sweeps on the GPU ----------------------------------------------------
if [ "${SCALING:-0}" = "1" ]; then
  timeout 300 "$PY" benchmarks/scaling.py --encoder 101 --sweeps image,replay \
    --image-sizes "96,352;192,704;384,1408" --replay-size 384,1408 --replay-counts 0:0,1:1,2:2,4:4 \
    --iters 10 --json "$OUT_DIR/scaling_gpu.json" --plots "$OUT_DIR/plots" \
    || echo "scaling.py failed or timed out (rc $?)" >&2
fi

ls -l "$OUT_DIR"
