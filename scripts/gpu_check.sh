#!/usr/bin/env bash
# The one prepared run on a lent NVIDIA machine (../shared/gpu/README.md): correctness of the
# kernel against the float64 reference on the GPU, then the kernel and accuracy benchmarks.
#
# On the development machine, from the project root:
#   bash ../shared/gpu/prepare.sh pytest pluggy iniconfig packaging hypothesis attrs sortedcontainers
# then one device call with carry [".gpu"] and the command:
#   bash .gpu/run.sh bash scripts/gpu_check.sh
# Results land in $OUT (the device tool brings them back).
set -u
OUT=${OUT:-/tmp/mlvq-gpu-out}
mkdir -p "$OUT"
# The repository's folders install as mlvq.kernels, mlvq.bench, ...: without pip there, lay the
# same namespace out with links.
pkg=/tmp/mlvq-pkg
rm -rf "$pkg" && mkdir -p "$pkg/mlvq"
for f in mlvq/*; do ln -s "$PWD/$f" "$pkg/mlvq/"; done
for d in kernels service clients encoder bench; do ln -s "$PWD/$d" "$pkg/mlvq/$d"; done
export PYTHONPATH="$pkg${PYTHONPATH:+:$PYTHONPATH}"

python3 -m mlvq devices 2>/dev/null || python3 -c 'from mlvq.kernels.opencl import list_devices; [print(k, n) for k, (n, _) in enumerate(list_devices())]'
NAME=${MLVQ_GPU_NAME:-NVIDIA}  # a device-name substring (set it to try the script on PoCL)
gpus=$(python3 -c "from mlvq.kernels.opencl import list_devices; print(','.join(str(k) for k, (n, _) in enumerate(list_devices()) if '$NAME'.upper() in n.upper()))")
[ -n "$gpus" ] || { echo "no OpenCL device named like $NAME: nothing to check here"; exit 1; }
export MLVQ_TEST_DEVICES=$gpus
status=0
timeout 240 python3 -m pytest -q -p no:cacheprovider tests/test_kernel.py tests/test_contract_vectors.py \
  2>&1 | tee "$OUT/tests_gpu.txt" | tail -15 || status=1
timeout 150 python3 -m mlvq.bench.kernel --device "$NAME" --json "$OUT/bench_kernel_gpu.json" \
  > "$OUT/bench_kernel_gpu.txt" 2>&1 || status=1
cat "$OUT/bench_kernel_gpu.txt"
timeout 60 python3 -m mlvq.bench.accuracy --device "$NAME" --json "$OUT/bench_accuracy_gpu.json" \
  > "$OUT/bench_accuracy_gpu.txt" 2>&1 || status=1
head -16 "$OUT/bench_accuracy_gpu.txt"
exit $status
