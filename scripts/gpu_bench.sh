#!/usr/bin/env bash
# The GPU figures of the README (Speed): `rcfusion bench` on wgpu and the same network in PyTorch
# CUDA, at batch 64 and 224² (D = 512, M = 50, 51 classes), one JSON line each, into
# $OUT/gpu.jsonl (default ./gpu-bench). Meant for a machine with a GPU, its Vulkan driver and
# PyTorch with CUDA installed; a prebuilt binary can be given as RCFUSION.
#
#     RCFUSION=target/release/rcfusion bash scripts/gpu_bench.sh
set -uo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-gpu-bench}
mkdir -p "$out"
results="$out/gpu.jsonl"
: >"$results"
bin=${RCFUSION:-target/release/rcfusion}
[ -x "$bin" ] || cargo build --release
config="$out/wgpu.toml"
printf 'backend = "wgpu"\n' >"$config"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >"$out/gpu.txt" 2>&1 || true
for mode in infer train train-frozen; do
    # The first steps compile and autotune kernels; --steps 5 leaves a median of settled ones.
    timeout 240 "$bin" bench --config "$config" --mode "$mode" --batch 64 --steps 5 --json \
        >>"$results" 2>>"$out/rcfusion.log" || echo "{\"mode\":\"$mode\",\"backend\":\"wgpu\",\"error\":\"exit $?\"}" >>"$results"
done
for mode in infer train train-frozen; do
    timeout 120 python3 scripts/bench_pytorch.py --device cuda --mode "$mode" --batch 64 --steps 5 \
        >>"$results" 2>>"$out/pytorch.log" || echo "{\"mode\":\"$mode\",\"backend\":\"pytorch-cuda\",\"error\":\"exit $?\"}" >>"$results"
done
cat "$results"
