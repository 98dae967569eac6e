#!/usr/bin/env bash
# The GPU checks of issue 12 as one short script, for a machine with one CUDA GPU and no network
# (run from the repository root; writes its outputs to $OUT, default gpu_check_out/):
#   1. the CUDA path of `train` (small, 200 steps) and its step time against the CPU's;
#   2. the `paper` preset's step time and peak GPU memory at batch 8 (the gsplat backend when it is installed);
#   3. torchrun on the GPU (the NCCL path), 20 steps;
#   4. tests/test_devices.py: a GPU-trained model evaluated on the CPU, bench-train's peak memory, and the
#      gsplat-vs-torch agreement (skipped without gsplat, which compiles its CUDA code on first use: minutes).
# data_samples/results/paper_scale.md's table takes the numbers it prints.
set -euo pipefail
OUT=${OUT:-gpu_check_out}
mkdir -p "$OUT"
export PYTHONPATH=$PWD
py() { python -m legau_min "$@"; }
python -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name(0))" \
    | tee "$OUT/env.txt"
py make-data --out data/gpu_check --instances-per-category 8 --samples-per-instance 8 --no-progress | tee "$OUT/data.txt"

# 1. train small on the GPU; bench-train on the GPU and on the CPU (same data, same step)
py train --config small --data data/gpu_check --out runs/gpu_check_small --steps 200 --device cuda --val-every 0 \
    --val-samples 48 --no-progress --no-cache --overwrite 2>&1 | tee "$OUT/train_small_cuda.txt"
py bench-train --config small --data data/gpu_check --device cuda --repeats 10 2>&1 | tee "$OUT/bench_small_cuda.txt"
py bench-train --config small --data data/gpu_check --device cpu --repeats 3 --threads 8 2>&1 | tee "$OUT/bench_small_cpu.txt"

# 2. paper at batch 8 (torch splatter, then gsplat if it is installed)
py bench-train --config paper --data data/gpu_check --device cuda --batch-size 8 --repeats 3 2>&1 \
    | tee "$OUT/bench_paper_b8_torch.txt" || echo "paper/torch failed (see above)"
if python -c "import gsplat" 2>/dev/null; then
    py bench-train --config paper --data data/gpu_check --device cuda --batch-size 8 --repeats 3 --splat-backend gsplat \
        2>&1 | tee "$OUT/bench_paper_b8_gsplat.txt" || echo "paper/gsplat failed (see above)"
fi
py bench-model --device cuda --presets small,paper --steps 5 2>&1 | tee "$OUT/bench_model_cuda.txt"

# 3. torchrun with NCCL on one GPU
torchrun --nproc_per_node 1 -m legau_min train --config tiny --data data/gpu_check --out runs/gpu_check_ddp --steps 20 \
    --batch-size 8 --device cuda --val-samples 0 --no-progress --no-cache --overwrite 2>&1 | tee "$OUT/torchrun_1gpu.txt"

# 4. the GPU tests
python -m pytest -q -rs tests/test_devices.py 2>&1 | tee "$OUT/test_devices.txt"
