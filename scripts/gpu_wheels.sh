#!/usr/bin/env bash
# Fetch onnxruntime-gpu for the lent NVIDIA machines (Python 3.12, CUDA 13) and cut it into parts
# small enough to travel with the working tree, one part a call (the device tool carries at most
# 64 MiB a call, the repository included; the wheel is 240 MiB). Run here, in the repository root:
#   bash scripts/gpu_wheels.sh            # writes .gpu/ort.part-00 ... and .gpu/SHA256
# then on the device machine, back to back (it is given back after 30 s idle, and the parts with it):
#   run(carry=[".gpu/ort.part-00"], command="ls -l .gpu")      ... one call a part ...
#   run(carry=[".gpu/ort.part-04", ".gpu/SHA256"], command="bash scripts/gpu_check.sh")
# Parts carried by earlier calls stay on the warm machine (ignored paths are kept between calls).
set -euo pipefail
cd "$(dirname "$0")/.."
usage() { sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; }
case "${1:-}" in -h|--help) usage; exit 0 ;; esac
VERSION="${ORT_GPU_VERSION:-1.32.0}"   # 1.32 is built for CUDA 13 and cuDNN 9 for CUDA 13, as the machines' image
PART="${PART_SIZE:-50M}"
mkdir -p .gpu
rm -f .gpu/ort.part-* .gpu/SHA256
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d .gpu "onnxruntime-gpu==$VERSION"
whl=$(ls .gpu/onnxruntime_gpu-"$VERSION"-*.whl)
(cd .gpu && sha256sum "$(basename "$whl")" > SHA256)
split -b "$PART" -d "$whl" .gpu/ort.part-
rm -f "$whl"
ls -l .gpu
echo "carry each .gpu/ort.part-NN in its own call, the last one with .gpu/SHA256, then: bash scripts/gpu_check.sh"
