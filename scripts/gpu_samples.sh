#!/usr/bin/env bash
# Issues 45 and 46 on a GPU (docs/performance.md "512³ image", docs/accuracy.md E4 and the cubic arrays), run
# from the repository root with warp-lang importable; results to $OUT. Each stage has its own timeout.
# usage: bash scripts/gpu_samples.sh STAGE...   stages: image512, e4, tencate (E1-E3), staircase (E1-E4 with
# particles.surface = "bounce_back", C_v 2), arrays
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
for stage in "$@"; do
  case $stage in
    image512)
      timeout ${IMG_S:-330} python3 scripts/gpu_image512.py 512 --device cuda:0 --budget-s ${IMG_BUDGET_S:-170} \
        > "$OUT/image512.json" 2> "$OUT/image512.err"; tail -2 "$OUT/image512.err"; cat "$OUT/image512.json" ;;
    e4)
      for c in ${E4_RUNS:-"9 0.53" "12 0.53" "16 0.55"}; do
        timeout ${E4_S:-100} python3 scripts/ten_cate.py $c --device cuda:0 2>&1 | grep -v "^Module\|^Warp\|^   " | tail -9
      done | tee "$OUT/e4.txt" ;;
    tencate)
      for r in ${TC_RUNS:-"E1 12 1.0" "E2 12 0.7" "E3 12 0.58" "E1 16 1.0" "E2 16 0.7" "E3 16 0.58"}; do
        set -- $r
        timeout ${TC_S:-100} python3 scripts/ten_cate.py $2 $3 --experiment $1 --device cuda:0 2>&1 \
          | grep -v "^Module\|^Warp\|^   \|  t = " | tail -4
      done | tee "$OUT/tencate.txt" ;;
    staircase)
      for r in ${SC_RUNS:-"E1 12 1.0" "E2 12 0.7" "E3 12 0.58" "E4 12 0.53" "E1 16 1.0" "E2 16 0.7" "E3 16 0.58" "E4 16 0.55"}; do
        set -- $r
        timeout ${SC_S:-100} python3 scripts/ten_cate.py $2 $3 particles.surface=bounce_back particles.virtual_mass=2 \
          --experiment $1 --device cuda:0 2>&1 | grep -v "^Module\|^Warp\|^   \|  t = " | tail -4
      done | tee "$OUT/staircase.txt" ;;
    arrays)
      timeout ${ARR_S:-150} python3 scripts/cubic_arrays.py sc,bcc,fcc 0.027 16 --device cuda:0 2>&1 \
        | grep "cells/d" | tee "$OUT/arrays.txt" ;;
  esac
done
