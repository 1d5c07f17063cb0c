#!/usr/bin/env bash
# Network size against accuracy and runtime speed (issue 8's size table): trains the default
# subject at each size with the bundled profile's command and step budget, evaluates it on the
# README's held-out motions (256 cells) and times it in the streaming runtime (128 and 256 cells,
# surface tracking, no baselines; two rounds after all training, the second in reverse order, as
# this machine's speed drifts), one job at a time so nothing shares the cores.
# Needs the README's training and held-out data (data/default-walk, data/default-random40,
# data/test-random, data/test-walk). About 30 min a size on a 2-core CPU. Writes profiles and JSON
# under out/sizes; a step already done is skipped when run again. SIZES="mid small" picks sizes.
# Usage: [SIZES="default mid small tiny"] scripts/size_comparison.sh
set -euo pipefail
if [ "${1:-}" = "--help" ] || [ "${1:-}" = "-h" ]; then sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 0; fi
cd "$(dirname "$0")/.."
. scripts/_steps.sh
NG=.venv/bin/ngif
O=out/sizes
mkdir -p "$O"
for d in default-walk default-random40 test-random test-walk; do
  [ -f data/$d/subject.json ] || { echo "data/$d: missing; make it with the README's ngif synth commands" >&2; exit 2; }
done
size_flags() {
  case "$1" in
    default) echo "" ;;  # f_w 3x128, f_def 3x128, f_CSDF 4x128 (skip), f_norm 3x64
    mid) echo "--set model.weights_net.width=64 --set model.deform_net.width=64" ;;
    small) echo "--set model.weights_net.width=64 --set model.deform_net.width=64 --set model.sdf_net.width=96 --set model.normal_net.width=32" ;;
    tiny) echo "--set model.weights_net.width=64 --set model.weights_net.depth=2 --set model.deform_net.width=64 --set model.deform_net.depth=2 --set model.sdf_net.width=96 --set model.normal_net.width=32" ;;
    *) echo "size '$1': expected default, mid, small or tiny" >&2; return 2 ;;
  esac
}
SIZES=${SIZES:-"default mid small tiny"}
for s in $SIZES; do size_flags "$s" > /dev/null; done
for s in $SIZES; do
  F=$(size_flags "$s")
  # shellcheck disable=SC2086
  [ -f $O/$s.ngif ] && [ -s $O/train_$s.json ] || \
    into $O/train_$s.json $NG train --data data/default-walk --data data/default-random40 --out $O/$s.ngif $F --json
  [ -s $O/eval_$s.json ] || into $O/eval_$s.json $NG eval --profile $O/$s.ngif --data data/test-random --data data/test-walk --json
done
# timed after all training, every size once a round, two rounds (the second in reverse order): this
# machine's speed drifts
REV=$(echo $SIZES | tr ' ' '\n' | tac | tr '\n' ' ')
for r in 1 2; do
  [ $r = 1 ] && ORDER=$SIZES || ORDER=$REV
  for s in $ORDER; do
    [ -s $O/bench_${s}_r$r.json ] || into $O/bench_${s}_r$r.json $NG bench --profile $O/$s.ngif --frames 12 --dense-frames 0 --cube-frames 0 \
       --live-seconds 0 --json
    [ -s $O/field_${s}_r$r.json ] || into $O/field_${s}_r$r.json $NG bench field --profile $O/$s.ngif --json
  done
done
.venv/bin/python - "$O" $SIZES <<'PY'
import json, sys
O, sizes = sys.argv[1], sys.argv[2:]
print("| size | SDF MACs a point | P2S mm | Chamfer mm | IoU | F@1cm | normals | training min | SDF points/s | fps 128 | fps 256 |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for s in sizes:
    e = json.load(open(f"{O}/eval_{s}.json"))["mean"]
    t = json.load(open(f"{O}/train_{s}.json"))
    b = [json.load(open(f"{O}/bench_{s}_r{r}.json")) for r in (1, 2)]
    f = [json.load(open(f"{O}/field_{s}_r{r}.json")) for r in (1, 2)]
    fps = lambda res: " / ".join(f"{x['resolutions'][res]['fps']:.2f}" for x in b)  # noqa: E731
    print(f"| {s} | {b[0]['flops_per_point']['sdf'] / 2000:.0f}k | {e['p2s_mm']:.2f} | {e['chamfer_mm']:.2f} | {e['iou']:.4f} | "
          f"{100 * e['fscore']:.1f} % | {e['normal_error_deg']:.1f}° | {t['total_seconds'] / 60:.1f} | "
          + " / ".join(f"{x['sdf_points_per_s'] / 1000:.0f}k" for x in f) + f" | {fps('128')} | {fps('256')} |")
PY
