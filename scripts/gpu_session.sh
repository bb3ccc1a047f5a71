#!/usr/bin/env bash
# GPU benchmark and validation stages (docs/performance.md, "Running the GPU benchmarks"), run from the
# repository root with warp-lang installed (pip); results go to $OUT (default /tmp/out).
# usage: bash scripts/gpu_session.sh STAGE...
#   docs: every figure the docs quote (= info all storage validate graphs)
#   info lbm graphs dem coupled frozen storage fluidization perf core experiments probe all validate quick table3
#   next frozen_base frozen_old: same-card comparisons with an older tree of the code unpacked under
#     gpu_inputs/ (`git archive COMMIT warp_lbmdem kernels scenes`)
# A packing made on the CPU (gpu_inputs/default_packing.npz: python scripts/make_packing.py default
# gpu_inputs/default_packing.npz) spares the GPU the packing run.
# Each stage logs under $OUT and has its own timeout, so a slow stage cannot cost the others' results.
# PYTHONPATH from the environment is kept (a Warp installed elsewhere can be named there), with the
# repository prepended.
export CALLER_PYTHONPATH=${CALLER_PYTHONPATH-${PYTHONPATH:-}}
export PYTHONPATH=$PWD${CALLER_PYTHONPATH:+:$CALLER_PYTHONPATH} PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
L="python3 -m warp_lbmdem.cli"
PK=""; [ -f gpu_inputs/default_packing.npz ] && PK="--packing gpu_inputs/default_packing.npz"
# "next": fp16/fp32 256³ and the frozen bed, where the frozen step's time goes, and the same figures
# from an older tree (gpu_inputs/base) on the same card
args=()
for stage in "$@"; do
  # (experiments, with EXP_LBM empty: only the frozen bench over the fluid-cell list)
  if [ "$stage" = next ]; then args+=(info core probe experiments frozen_base); export EXP_LBM=${EXP_LBM-}
  elif [ "$stage" = docs ]; then args+=(info all storage validate graphs)
  else args+=("$stage"); fi
done
set -- "${args[@]}"
for stage in "$@"; do
  t0=$(date +%s)
  case $stage in
    info) nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.sm,clocks.mem --format=csv | tee "$OUT/info.txt"
          $L info 2>&1 | tee -a "$OUT/info.txt" ;;
    lbm) timeout ${LBM_S:-220} python3 scripts/gpu_lbm.py 256 2>&1 | tee "$OUT/lbm.log" ;;
    graphs) LBMDEM_TEST_DEVICE=cuda:0 timeout ${GRAPHS_S:-150} python3 -m pytest -q -p no:cacheprovider \
              tests/test_graphs.py 2>&1 | tee "$OUT/graphs.log" ;;
    dem) for n in ${DEM_N:-100000 1000000}; do
           timeout ${DEM_S:-90} $L bench dem --particles $n --device cuda:0 --json 2>&1 | tee -a "$OUT/dem.log"; done ;;
    coupled) timeout ${COUPLED_S:-120} $L bench coupled --cells-per-diameter 12 --device cuda:0 --json $PK 2>&1 \
               | tee "$OUT/coupled.log" ;;
    frozen) timeout ${FROZEN_S:-150} $L bench coupled --bed frozen --cells-per-diameter ${FROZEN_CPD:-36} \
              --device cuda:0 --json $PK 2>&1 | tee "$OUT/frozen.log" ;;
    fluidization) timeout ${FLUID_S:-150} $L bench fluidization --device cuda:0 --json 2>&1 | tee "$OUT/fluidization.log" ;;
    perf) # the figures that change with the fluid kernel: 256³ fp32/fp16, the frozen and moving bed at
          # 36 cells/d and the 50 k-grain fluidisation, each run's JSON appended to perf.json
          ( for p in fp32 fp16; do timeout 60 $L bench lbm --size 256 --steps 40 --precision $p --device cuda:0 --json; done
            timeout ${FROZEN_S:-120} $L bench coupled --bed frozen --cells-per-diameter 36 \
              --device cuda:0 --json $PK
            [ "${PERF_MOVING:-1}" = 1 ] && timeout ${MOVING_S:-90} $L bench coupled --bed moving --cells-per-diameter 36 --device cuda:0 --json $PK
            [ "${PERF_FLUIDIZATION:-1}" = 1 ] && timeout ${FLUID_S:-200} $L bench fluidization --device cuda:0 --json
          ) > "$OUT/perf.json" 2> "$OUT/perf.err"; tail -3 "$OUT/perf.err"
          python3 - "$OUT/perf.json" <<'PY' 2>&1 | tee "$OUT/perf.txt"
import json, sys
from warp_lbmdem.bench import format_table
text, rows, dec = open(sys.argv[1]).read(), [], json.JSONDecoder()
i = 0
while True:  # the commands' JSON documents one after the other
    while i < len(text) and text[i].isspace():
        i += 1
    if i >= len(text):
        break
    obj, i = dec.raw_decode(text, i)
    rows.extend(obj if isinstance(obj, list) else [obj])
print(format_table(rows))
PY
          ;;
    core) # the two open targets first, for a short device budget: fp16 at 256³, the frozen bed at
          # 36 cells/d (its row carries the empty box of as many cells), then fp32 at 256³
          for p in fp16 fp32; do
            [ $p = fp32 ] && timeout ${FROZEN_S:-120} $L bench coupled --bed frozen --cells-per-diameter 36 \
              --device cuda:0 --json $PK 2>>"$OUT/core.err" | tee -a "$OUT/core.json"
            timeout 60 $L bench lbm --size 256 --steps 40 --precision $p --device cuda:0 --json 2>>"$OUT/core.err" \
              | tee -a "$OUT/core.json"
          done ;;
    storage) # entry 23: the frozen bed at 36 cells/d with every lattice cell stored and with the
             # fluid cells only (one row each, the same packing and empty box), then both storages'
             # populations compared bit for bit after the same steps on this device; the boundary of the
             # docs' figures is psm (STORAGE_BOUNDARY=interpolated, or a comma list, for the others)
             timeout ${STORAGE_S:-200} $L bench coupled --bed frozen --cells-per-diameter ${FROZEN_CPD:-36} \
               --storage ${STORAGE_LIST:-lattice,fluid} --solid-boundary ${STORAGE_BOUNDARY:-psm} \
               --device cuda:0 --json $PK 2>>"$OUT/storage.err" | tee "$OUT/storage.json"
             # (STORAGE_LIST=fluid: the fluid row only, with its own empty box, for the shortest call;
             # STORAGE_CHECK=0 skips the bit-for-bit check; an older tree's kernel on the same card: frozen_old)
             [ "${STORAGE_CHECK:-1}" = 1 ] && timeout 120 python3 scripts/gpu_fluid_storage.py cuda:0 12 40 ${STORAGE_PRECISIONS:-fp32,fp16} 2>>"$OUT/storage.err" | tee "$OUT/storage_check.txt" ;;
    probe) timeout ${PROBE_S:-300} python3 scripts/gpu_frozen_probe.py ${FROZEN_CPD:-36} cuda:0 2>&1 | grep '^{' \
             | tee "$OUT/frozen_probe.txt" ;;
    experiments) timeout ${EXP_S:-120} python3 scripts/gpu_experiments.py 256 2>&1 | grep '^{' | tee "$OUT/experiments.txt" ;;
    frozen_base) OLD_TREE=base OLD_PRECISIONS="fp16 fp32" bash "$0" frozen_old ;;
    frozen_old) # the frozen bed with the kernel tree in gpu_inputs/pre_fast (an older commit's
                # warp_lbmdem/ and kernels/), for a same-card comparison
                ( cd gpu_inputs/${OLD_TREE:-pre_fast} && export PYTHONPATH=$PWD${CALLER_PYTHONPATH:+:$CALLER_PYTHONPATH}
                  for p in ${OLD_PRECISIONS:-fp16}; do
                    timeout 60 $L bench lbm --size 256 --steps 40 --precision $p --device cuda:0 --json; done
                  timeout ${FROZEN_S:-120} $L bench coupled --bed frozen --cells-per-diameter 36 --device cuda:0 \
                    --json --packing ../default_packing.npz ) > "$OUT/frozen_old.json" 2> "$OUT/frozen_old.err"
                tail -2 "$OUT/frozen_old.err"
                grep -o '"mlups[^,]*\|"seconds_per_step[^,]*\|"fluid_fraction[^,]*\|"kernel_registers[^,]*' \
                  "$OUT/frozen_old.json" ;;
    all) timeout ${ALL_S:-420} $L bench all --device cuda:0 --json $PK > "$OUT/bench_all.json" 2> "$OUT/bench_all.err"
         echo "bench all rc $?"; tail -5 "$OUT/bench_all.err"
         python3 -c "import json,sys; from warp_lbmdem.bench import format_table; print(format_table(json.load(open(sys.argv[1]))))" \
           "$OUT/bench_all.json" 2>&1 | tee "$OUT/bench_all.txt" ;;
    validate) for g in ${VALIDATE_GROUPS:-fluid dem coupling}; do
                timeout ${VALIDATE_S:-200} $L validate $g --device cuda:0 --json "$OUT/validate_$g.json" 2>&1 \
                  | tee -a "$OUT/validate.log"; done ;;
    table3) # Table 3 of the source study at 16 cells/d50 (T3_CPD="24 32" for the finer levels), on the
            # CPU-made packings of the 8 cells/d runs (gpu_inputs/packing_n0XX.npz: python
            # scripts/make_packing.py permeability_n039 gpu_inputs/packing_n039.npz, and n046); results.json and
            # the velocity slice of each run under $OUT/table3/; no checkpoints or USD frames;
            # T3_N picks the cases (default "n039 n046"), T3_S the limit per run (32 cells/d: ~100-165 s on an H200)
            # T3_BOUNDARY=psm: the partially saturated cells of docs/table3.md's 8-32 cells/d table (default: the scene's)
            for c in ${T3_CPD:-16}; do for n in ${T3_N:-n039 n046}; do
              d=/tmp/t3/${n}_$c; o="$OUT/table3/${n}_$c"; mkdir -p "$o"
              timeout ${T3_S:-150} $L run permeability_$n --device cuda:0 --out $d --overwrite --quiet \
                --set domain.cells_per_diameter=$c --set run.max_steps=${T3_STEPS:-120000} \
                --set run.checkpoint_interval=0 --set run.output_frames=0 ${T3_BOUNDARY:+--set fluid.solid_boundary=$T3_BOUNDARY} \
                --set particles.source=file --set particles.file=$PWD/gpu_inputs/packing_$n.npz 2>&1 \
                | tail -4 | tee -a "$OUT/table3.log"
              cp $d/results.json $d/*.png "$o/" 2>/dev/null; done; done ;;
    quick) timeout 300 $L validate --quick --device cuda:0 --json "$OUT/validate_quick.json" 2>&1 \
             | tee "$OUT/validate_quick.log" ;;
  esac
  echo "== stage $stage: $(( $(date +%s) - t0 )) s"
done
