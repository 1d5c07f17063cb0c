#!/usr/bin/env bash
# Issue 9's GPU check on a lent NVIDIA machine: the runtime benchmark with onnxruntime's CUDA
# execution provider (frames per second at 128 and 256 cells), the same benchmark on that machine's
# CPU beside it, and training throughput on the GPU. Run from the repository root, on the device
# machine, after scripts/gpu_wheels.sh's parts have travelled (see there); without them it uses
# whatever onnxruntime is installed (CPU only on the machines' image, and says so).
# Writes its JSON and a log under $OUT (the device tool's folder) or out/gpu. PYTHON: the interpreter
# (default python3, which holds torch there; here, .venv/bin/python).
set -uo pipefail
cd "$(dirname "$0")/.."
case "${1:-}" in -h|--help) sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;; esac
OUT="${OUT:-out/gpu}"
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
PY="${PYTHON:-python3}"
log() { echo "== $*" | tee -a "$OUT/log.txt"; }
if ls .gpu/ort.part-* >/dev/null 2>&1; then
    whl="/tmp/$(cut -d' ' -f3 .gpu/SHA256)"
    cat .gpu/ort.part-* > "$whl"
    (cd /tmp && sha256sum -c "$OLDPWD/.gpu/SHA256") || { log "the wheel's parts do not add up (a part missing?)"; ls -l .gpu; exit 2; }
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$whl" || exit 2
    export PYTHONPATH="/tmp/site:$PWD"
else
    export PYTHONPATH="$PWD"
fi
# the CUDA 13 and cuDNN libraries of the image's nvidia-* packages, for onnxruntime's CUDA provider
NV=$("$PY" -c "import nvidia, os; print(':'.join(sorted({os.path.join(p, d, 'lib') for p in nvidia.__path__ for d in os.listdir(p) if os.path.isdir(os.path.join(p, d, 'lib'))})))" 2>/dev/null)
export LD_LIBRARY_PATH="${NV}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 | tee -a "$OUT/log.txt"
"$PY" -c "import onnxruntime as o; print('onnxruntime', o.__version__, o.get_available_providers())" 2>&1 | tee -a "$OUT/log.txt"
B="$PY -m app.cli bench"
log "CUDA, chunks of 8192 (the CPU default) and 262144 points"
$B --cuda --frames 24 --dense-frames 2 --cube-frames 1 --live-seconds 4 --json > "$OUT/bench_cuda.json" 2>> "$OUT/log.txt" \
    && log "wrote bench_cuda.json" || log "CUDA benchmark failed (log.txt says why)"
$B --cuda --chunk 262144 --frames 24 --dense-frames 0 --cube-frames 0 --live-seconds 0 --json \
    > "$OUT/bench_cuda_chunk.json" 2>> "$OUT/log.txt" && log "wrote bench_cuda_chunk.json" || log "failed (log.txt says why)"
log "the same machine's CPU"
$B --frames 12 --dense-frames 1 --cube-frames 0 --live-seconds 0 --json > "$OUT/bench_cpu.json" 2>> "$OUT/log.txt" \
    && log "wrote bench_cpu.json" || log "CPU benchmark failed"
log "training throughput (torch on the GPU, fp32 and bf16)"
$B train --precision both --steps 40 --json > "$OUT/train_gpu.json" 2>> "$OUT/log.txt" && log "wrote train_gpu.json" || log "failed (log.txt says why)"
"$PY" - "$OUT" <<'EOF' 2>&1 | tee -a "$OUT/log.txt"
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
for name in ("bench_cuda.json", "bench_cuda_chunk.json", "bench_cpu.json"):
    p = out / name
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError):
        print(name, "missing or empty")
        continue
    print(name, d.get("providers"), {k: d.get(k) for k in ("fps_128", "fps_256", "speedup_vs_dense_256",
                                                         "missing_area_fraction")})
    for r, v in d.get("resolutions", {}).items():
        print("  ", r, "ms per stage", v.get("stage_ms"))
EOF
