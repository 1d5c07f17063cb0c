#!/usr/bin/env bash
# Issue 11's comparison: one multi-subject model against single-subject models of the same three
# synthetic subjects, on held-out random poses. Writes data under data/ms and profiles, training
# summaries and evaluations (JSON) under out/ms2 (out/ms2-full-pose with FULL_POSE=true); a step
# already done is skipped when run again.
# About 2 h on a 2-core CPU (synthesis 11 min, three single models of 9,000 steps 9 min each, the
# multi-subject model at 9,000 and at 27,000 steps, nine evaluations at 256 cells).
# The README's figures were measured with w o theta alone (model.full_pose=false, kept here so
# the script repeats them); FULL_POSE=true trains with the whole pose, today's default.
# Usage: [FULL_POSE=true] scripts/multi_subject_comparison.sh
set -euo pipefail
if [ "${1:-}" = "--help" ] || [ "${1:-}" = "-h" ]; then sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 0; fi
cd "$(dirname "$0")/.."
. scripts/_steps.sh
NG=.venv/bin/ngif
case "${FULL_POSE:-false}" in true) O=out/ms2-full-pose ;; false) O=out/ms2 ;;
  *) echo "FULL_POSE: expected true or false, got '$FULL_POSE'" >&2; exit 2 ;; esac
mkdir -p "$O"
POSE="--set model.full_pose=${FULL_POSE:-false}"
S9="$POSE --set stages.0.steps=500 --set stages.1.steps=2000 --set stages.2.steps=5800 --set stages.3.steps=700"
S27="$POSE --set stages.0.steps=1500 --set stages.1.steps=5800 --set stages.2.steps=17600 --set stages.3.steps=2100"
VAL_M="--set validation.sequences=default-random/random_003,dress-random/random_003,trousers-random/random_003"
ALL=""
for s in default dress trousers; do
  [ -f data/ms/$s-walk/subject.json ] || $NG synth --subject $s --motion default --frames 26 --every 16 --out data/ms/$s-walk
  [ -f data/ms/$s-random/subject.json ] || $NG synth --subject $s --random 4 --every 6 --out data/ms/$s-random
  [ -f data/ms/$s-test/subject.json ] || $NG synth --subject $s --random 1 --seed 7 --every 6 --out data/ms/$s-test
  ALL="$ALL --data data/ms/$s-walk --data data/ms/$s-random"
done
for s in default dress trousers; do
  [ -f $O/single-$s.ngif ] || into $O/train_single_$s.json $NG train --data data/ms/$s-walk --data data/ms/$s-random \
     --set validation.sequences=$s-random/random_003 --out $O/single-$s.ngif $S9 --json
done
[ -f $O/multi9k.ngif ] || into $O/train_multi9k.json $NG train --config multi-subject $ALL $VAL_M --out $O/multi9k.ngif $S9 --json
[ -f $O/multi27k.ngif ] || into $O/train_multi27k.json $NG train --config multi-subject $ALL $VAL_M --out $O/multi27k.ngif $S27 --json
for s in default dress trousers; do
  for m in single-$s multi9k multi27k; do
    [ -s $O/eval_${m}_$s.json ] || into $O/eval_${m}_$s.json $NG eval --profile $O/$m.ngif --data data/ms/$s-test \
       --resolution 256 --samples 100000 --json
  done
done
.venv/bin/python - "$O" <<'PY'
import json, sys
O = sys.argv[1]
print("| subject | model | P2S mm | Chamfer mm | IoU | F@1cm | normals | multi vs single P2S |")
print("|---|---|---|---|---|---|---|---|")
for s in ("default", "dress", "trousers"):
    single = json.load(open(f"{O}/eval_single-{s}_{s}.json"))["mean"]
    for name in ("single", "multi9k", "multi27k"):
        m = single if name == "single" else json.load(open(f"{O}/eval_{name}_{s}.json"))["mean"]
        rel = "" if name == "single" else f"{100 * (m['p2s_mm'] / single['p2s_mm'] - 1):+.1f} %"
        print(f"| {s} | {name} | {m['p2s_mm']:.2f} | {m['chamfer_mm']:.2f} | {m['iou']:.3f} | "
              f"{100 * m['fscore']:.1f} % | {m['normal_error_deg']:.1f} | {rel} |")
PY
