#!/usr/bin/env bash
# One GPU call after the warp wheel is installed in ~/site (see docs/performance.md, "GPU session").
# usage: bash scripts/gpu_session.sh STAGE...   stages: info lbm dem coupled validate quick
# Every stage writes its log and JSON under $OUT and is bounded by its own timeout.
export PYTHONPATH=~/site:$PWD:$PYTHONPATH PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
L="python3 -m warp_lbmdem.cli"
for stage in "$@"; do
  t0=$(date +%s)
  case $stage in
    info) nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.sm,clocks.mem --format=csv | tee "$OUT/info.txt"
          $L info 2>&1 | tee -a "$OUT/info.txt" ;;
    lbm) timeout 300 python3 scripts/gpu_lbm.py 256 2>&1 | tee "$OUT/lbm.log" ;;
    dem) for n in 100000 1000000; do timeout 150 $L bench dem --particles $n --device cuda:0 --json 2>&1 | tee -a "$OUT/dem.log"; done ;;
    coupled) timeout 200 $L bench coupled --cells-per-diameter 12 --device cuda:0 --json 2>&1 | tee "$OUT/coupled.log" ;;
    validate) timeout ${VALIDATE_S:-540} $L validate --device cuda:0 --json "$OUT/validate_gpu.json" 2>&1 | tee "$OUT/validate.log" ;;
    quick) timeout 300 $L validate --quick --device cuda:0 --json "$OUT/validate_quick_gpu.json" 2>&1 | tee "$OUT/validate_quick.log" ;;
  esac
  echo "== stage $stage: $(( $(date +%s) - t0 )) s"
done
