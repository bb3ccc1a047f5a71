#!/usr/bin/env bash
# The GPU benchmark and validation stages (benchmarks/README.md): the product's `lbmdem bench`, `validate`
# and `run` commands and the helpers in tools/ and benchmarks/, on one device (DEVICE, default cuda:0).
# usage: bash benchmarks/run.sh STAGE...      (`bash benchmarks/run.sh help` lists the stages)
# Results go to $OUT (default /tmp/out), at most 8 files a stage. Every command runs under its stage's
# timeout variable, and no stage runs past STAGE_MAX_S seconds (default 570), so each stage fits a
# 10-minute call; a command the stage's time no longer covers is skipped, with a line saying so.
# PYTHONPATH from the environment is kept (a Warp installed elsewhere can be named there), with the
# repository prepended. A packing made on the CPU (python tools/make_packing.py default
# gpu_inputs/default_packing.npz) spares the benches the packing run.
ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT" || exit 2
export CALLER_PYTHONPATH=${CALLER_PYTHONPATH-${PYTHONPATH:-}}
export PYTHONPATH=$ROOT${CALLER_PYTHONPATH:+:$CALLER_PYTHONPATH} PYTHONUNBUFFERED=1
export OUT=${OUT:-/tmp/out}
mkdir -p "$OUT" gpu_inputs
D=${DEVICE:-cuda:0}
L="python3 -m warp_lbmdem.cli"
PK=""; [ -f gpu_inputs/default_packing.npz ] && PK="--packing gpu_inputs/default_packing.npz"
STAGES="info lbm tests default graphs dem coupled frozen fluidization moving_off moving_grain moving_lists perf core storage
probe experiments frozen_old all validate quick table3 converge converge_table3 image512 e4 tencate staircase
arrays mpi mpi_bench"

t() {  # t SECONDS COMMAND...: COMMAND under a timeout of SECONDS, cut to what is left of the stage's time
  local s=$1 left=$(( STAGE_END - $(date +%s) ))
  shift
  (( left < s )) && s=$left
  if (( s < 10 )); then echo "skipped, the stage's time is spent: $*" >&2; return 124; fi
  timeout "$s" "$@"
}

runs() {  # runs LIST: the ';'-separated entries of LIST, one a line
  local IFS=';'
  printf '%s\n' $1
}

table() {  # table FILE: the benches' JSON documents in FILE (one after the other) as format_table's table
  python3 - "$1" <<'PY'
import json, sys
from warp_lbmdem.bench import format_table
text, rows, dec = open(sys.argv[1]).read(), [], json.JSONDecoder()
i = 0
while True:
    while i < len(text) and text[i].isspace():
        i += 1
    if i >= len(text):
        break
    obj, i = dec.raw_decode(text, i)
    rows.extend(obj if isinstance(obj, list) else [obj])
print(format_table(rows))
PY
}

mpi_env() {  # mpi4py and the MPICH wheel installed with --target $MPISITE (benchmarks/README.md)
  MPISITE=${MPISITE:-$HOME/mpisite}
  export PYTHONPATH=$MPISITE:$PYTHONPATH
  MPIEXEC=$MPISITE/bin/mpiexec
}

[ $# -gt 0 ] || set -- help
for stage in "$@"; do
  STAGE_END=$(( $(date +%s) + ${STAGE_MAX_S:-570} ))
  t0=$(date +%s)
  case $stage in
    info) nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.sm,clocks.mem --format=csv | tee "$OUT/info.txt"
          $L info 2>&1 | tee -a "$OUT/info.txt" ;;
    lbm) # the fluid solver's checks on cuda:0 and bench_lbm at 256³ in every precision ($OUT/gpu_lbm.json)
         t ${LBM_S:-220} python3 benchmarks/gpu_lbm.py ${LBM_SIZES:-256} 2>&1 | tee "$OUT/lbm.log" ;;
    graphs) # the CUDA-graph tests and the split moving-grain step's bit identity, on the device
            t ${GRAPHS_S:-200} env LBMDEM_TEST_DEVICE=$D python3 -m pytest -q -p no:cacheprovider \
              ${GRAPHS_TESTS:-tests/test_graphs.py tests/test_moving_split.py} 2>&1 | tee "$OUT/graphs.log" ;;
    tests) # every device-generic test module on the device, TEST_WORKERS processes sharing it (pytest-xdist),
           # the slowest 30 named; $OUT/tests.log
           t ${TESTS_S:-540} python3 -m pytest -q --device $D -m "not slow" -p no:cacheprovider -n ${TEST_WORKERS:-8} \
             --durations=30 -rf --tb=short ${TESTS:-tests/test_lbm.py tests/test_solid_links.py tests/test_sphere_arrays.py \
             tests/test_coupling.py tests/test_moving_split.py tests/test_graphs.py tests/test_dem.py tests/test_extremes.py \
             tests/test_image.py tests/test_distributed.py} > "$OUT/tests.log" 2>&1; tail -60 "$OUT/tests.log" ;;
    default) # the default scene end to end on the device (its [cuda] plan; needs usd-core), timed; $OUT/default_run.txt
             rm -rf "$OUT/default_run"; t ${DEFAULT_S:-300} $L run --device $D --out "$OUT/default_run" \
               > "$OUT/default_run.txt" 2>&1; tail -4 "$OUT/default_run.txt"
             cp "$OUT/default_run/results.json" "$OUT/default_results.json" 2>/dev/null; rm -rf "$OUT/default_run" ;;
    dem) for n in ${DEM_N:-100000 1000000}; do
           t ${DEM_S:-90} $L bench dem --particles $n --device $D --json >> "$OUT/dem.json" 2>> "$OUT/dem.err"; done
         table "$OUT/dem.json" ;;
    coupled) t ${COUPLED_S:-120} $L bench coupled --cells-per-diameter ${COUPLED_CPD:-12} --device $D --json $PK \
               > "$OUT/coupled.json" 2> "$OUT/coupled.err"; table "$OUT/coupled.json" ;;
    frozen) t ${FROZEN_S:-150} $L bench coupled --bed frozen --cells-per-diameter ${FROZEN_CPD:-36} --device $D \
              --json $PK > "$OUT/frozen.json" 2> "$OUT/frozen.err"; table "$OUT/frozen.json" ;;
    fluidization) t ${FLUID_S:-150} $L bench fluidization --device $D --json ${FLUID_SWEEP:+--launch-sweep $FLUID_SWEEP} > "$OUT/fluidization.json" \
                    2> "$OUT/fluidization.err"; table "$OUT/fluidization.json" ;;
    moving_off|moving_grain|moving_lists)
      # the moving-grain bench at 36 cells/d and the fluidisation with the fluid step fused (off), one grain
      # kernel (grain) or split over lists (lists): LBMDEM_MOVING_SPLIT
      m=${stage#moving_}
      t ${MOVING_S:-120} env LBMDEM_MOVING_SPLIT=$m $L bench coupled --bed moving --cells-per-diameter 36 \
        --device $D --json $PK > "$OUT/moving_36_$m.json" 2> "$OUT/moving_36_$m.err"
      t ${FLUID_S:-150} env LBMDEM_MOVING_SPLIT=$m $L bench fluidization --device $D --json \
        > "$OUT/fluidization_$m.json" 2> "$OUT/fluidization_$m.err"
      tail -2 "$OUT/moving_36_$m.err" "$OUT/fluidization_$m.err" ;;
    perf) # the figures that change with the fluid kernel: 256³ fp32/fp16, the frozen and moving bed at
          # 36 cells/d and the 50 k-grain fluidisation, each run's JSON appended to perf.json
          ( for p in fp32 fp16; do t 60 $L bench lbm --size 256 --steps 40 --precision $p --device $D --json; done
            t ${FROZEN_S:-120} $L bench coupled --bed frozen --cells-per-diameter 36 --device $D --json $PK
            [ "${PERF_MOVING:-1}" = 1 ] && t ${MOVING_S:-90} $L bench coupled --bed moving --cells-per-diameter 36 \
              --device $D --json $PK
            [ "${PERF_FLUIDIZATION:-1}" = 1 ] && t ${FLUID_S:-200} $L bench fluidization --device $D --json
          ) > "$OUT/perf.json" 2> "$OUT/perf.err"; tail -3 "$OUT/perf.err"
          table "$OUT/perf.json" 2>&1 | tee "$OUT/perf.txt" ;;
    core) # the two open targets first: fp16 at 256³, the frozen bed at 36 cells/d (its row carries the
          # empty box of as many cells), then fp32 at 256³
          for p in fp16 fp32; do
            [ $p = fp32 ] && t ${FROZEN_S:-120} $L bench coupled --bed frozen --cells-per-diameter 36 \
              --device $D --json $PK 2>> "$OUT/core.err" | tee -a "$OUT/core.json"
            t 60 $L bench lbm --size 256 --steps 40 --precision $p --device $D --json 2>> "$OUT/core.err" \
              | tee -a "$OUT/core.json"
          done ;;
    storage) # the frozen bed at 36 cells/d with every lattice cell stored and with the fluid cells only (one
             # row each, the same packing and empty box; STORAGE_LIST=fluid for the fluid row alone), then
             # both storages' populations compared bit for bit after the same steps on this device
             # (STORAGE_CHECK=0 skips it); the boundary is psm (STORAGE_BOUNDARY: another, or a comma list)
             t ${STORAGE_S:-200} $L bench coupled --bed frozen --cells-per-diameter ${FROZEN_CPD:-36} \
               --storage ${STORAGE_LIST:-lattice,fluid} --solid-boundary ${STORAGE_BOUNDARY:-psm} \
               --device $D --json $PK 2>> "$OUT/storage.err" | tee "$OUT/storage.json"
             [ "${STORAGE_CHECK:-1}" = 1 ] && t ${STORAGE_CHECK_S:-120} python3 benchmarks/gpu_fluid_storage.py $D 12 40 \
               ${STORAGE_PRECISIONS:-fp32,fp16} 2>> "$OUT/storage.err" | tee "$OUT/storage_check.txt" ;;
    probe) # where the frozen bed's step spends its time ($OUT/frozen_probe.json)
           t ${PROBE_S:-300} python3 benchmarks/gpu_frozen_probe.py ${FROZEN_CPD:-36} $D 2>&1 | grep '^{' \
             | tee "$OUT/frozen_probe.txt" ;;
    experiments) # fp16 rounding variants (EXP_LBM, e.g. "fp16:nearest fp32:stochastic"; empty: none) and the
                 # frozen bed launched over its fluid-cell list ($OUT/experiments.json)
                 t ${EXP_S:-120} python3 benchmarks/gpu_experiments.py 256 2>&1 | grep '^{' | tee "$OUT/experiments.txt" ;;
    frozen_old) # 256³ (OLD_PRECISIONS) and the frozen bed with an older tree of the code, unpacked in
                # gpu_inputs/$OLD_TREE (`git archive COMMIT warp_lbmdem kernels scenes`), for a same-card comparison
                ( cd "gpu_inputs/${OLD_TREE:-base}" && export PYTHONPATH=$PWD${CALLER_PYTHONPATH:+:$CALLER_PYTHONPATH}
                  for p in ${OLD_PRECISIONS:-fp16 fp32}; do
                    t 60 $L bench lbm --size 256 --steps 40 --precision $p --device $D --json; done
                  t ${FROZEN_S:-120} $L bench coupled --bed frozen --cells-per-diameter 36 --device $D \
                    --json --packing ../default_packing.npz ) > "$OUT/frozen_old.json" 2> "$OUT/frozen_old.err"
                tail -2 "$OUT/frozen_old.err"
                grep -o '"mlups[^,]*\|"seconds_per_step[^,]*\|"fluid_fraction[^,]*\|"kernel_registers[^,]*' \
                  "$OUT/frozen_old.json" ;;
    all) t ${ALL_S:-420} $L bench all --device $D --json $PK > "$OUT/bench_all.json" 2> "$OUT/bench_all.err"
         echo "bench all rc $?"; tail -5 "$OUT/bench_all.err"
         table "$OUT/bench_all.json" 2>&1 | tee "$OUT/bench_all.txt" ;;
    validate) for g in ${VALIDATE_GROUPS:-fluid dem coupling}; do
                t ${VALIDATE_S:-200} $L validate $g --device $D --json "$OUT/validate_$g.json" 2>&1 \
                  | tee -a "$OUT/validate.log"; done ;;
    quick) t ${QUICK_S:-300} $L validate --quick --device $D --json "$OUT/validate_quick.json" 2>&1 \
             | tee "$OUT/validate_quick.log" ;;
    table3) # Table 3 of the source study (T3_CPD cells/d50, default 16; T3_N cases, default "n039 n046") on the
            # CPU-made packings gpu_inputs/packing_n039.npz and packing_n046.npz (tools/make_packing.py), no
            # checkpoints or frames; each run's results.json to $OUT/table3_CASE_CPD.json, its folder in
            # /tmp/t3/; T3_BOUNDARY=psm: the partially saturated cells (default: the scene's boundary)
            for c in ${T3_CPD:-16}; do for n in ${T3_N:-n039 n046}; do
              d=/tmp/t3/${n}_$c
              t ${T3_S:-150} $L run permeability_$n --device $D --out $d --overwrite --quiet \
                --set domain.cells_per_diameter=$c --set run.max_steps=${T3_STEPS:-120000} \
                --set run.checkpoint_interval=0 --set run.output_frames=0 ${T3_BOUNDARY:+--set fluid.solid_boundary=$T3_BOUNDARY} \
                --set particles.source=file --set particles.file=$PWD/gpu_inputs/packing_$n.npz 2>&1 \
                | tail -4 | tee -a "$OUT/table3.log"
              cp $d/results.json "$OUT/table3_${n}_$c.json" 2>/dev/null; done; done
            python3 tools/table3.py /tmp/t3/*_*/ 2>&1 | tee "$OUT/table3.txt" ;;
    converge) # the default bed at several resolutions per boundary model (tools/converge_study.py; CONV_CPD
              # for the CLI ladder, CONV2_B / CONV2_CPD for the others), then the frozen-bed bench of each boundary
              # (BENCH_B) at 36 cells/d with both storages
              P="python3 tools/converge_study.py default gpu_inputs/default_packing.npz"
              t ${CONV_S:-270} $P interpolated:cli ${CONV_CPD:-16,24,32,40,48,64} --device $D \
                --out "$OUT/converge_default.jsonl" --budget-s $(( ${CONV_S:-270} - 40 )) 2>&1 | tail -5
              t ${CONV2_S:-150} $P ${CONV2_B:-interpolated:parabolic,psm} ${CONV2_CPD:-24,32,48} --device $D \
                --out "$OUT/converge_default.jsonl" --budget-s $(( ${CONV2_S:-150} - 30 )) 2>&1 | tail -5
              t ${BENCH_S:-120} $L bench coupled --bed frozen --cells-per-diameter 36 --device $D --json \
                --packing gpu_inputs/default_packing.npz --storage lattice,fluid \
                --solid-boundary ${BENCH_B:-interpolated,interpolated:parabolic,psm} \
                > "$OUT/frozen_boundaries.json" 2> "$OUT/frozen_boundaries.err"
              tail -3 "$OUT/frozen_boundaries.err"; cat "$OUT/converge_default.jsonl" ;;
    converge_table3) # the two Table 3 beds at several resolutions with the CLI links (CT3_CPD); their packings
                     # are read from (or made into) gpu_inputs/packing_n039.npz and packing_n046.npz
                     for n in n039 n046; do
                       t ${CT3_S:-270} python3 tools/converge_study.py permeability_$n gpu_inputs/packing_$n.npz \
                         interpolated:cli ${CT3_CPD:-8,12,16,24,32} --device $D --out "$OUT/converge_table3.jsonl" \
                         --budget-s $(( ${CT3_S:-270} - 50 )) 2>&1 | tail -5
                     done
                     cat "$OUT/converge_table3.jsonl" ;;
    image512) # a 512³ image sample: set-up, peak device memory, step time and a run to steady state
              t ${IMG_S:-330} python3 benchmarks/gpu_image512.py ${IMG_N:-512} --device $D --budget-s ${IMG_BUDGET_S:-170} \
                > "$OUT/image512.json" 2> "$OUT/image512.err"; tail -2 "$OUT/image512.err"; cat "$OUT/image512.json" ;;
    e4) # the settling sphere of ten Cate's E4 at each "CELLS TAU" of E4_RUNS (';'-separated)
        mapfile -t R < <(runs "${E4_RUNS:-9 0.53;12 0.53;16 0.55}")
        for r in "${R[@]}"; do
          t ${E4_S:-100} python3 tools/ten_cate.py $r --device $D 2>&1 | grep -v "^Module\|^Warp\|^   " | tail -9
        done | tee "$OUT/e4.txt" ;;
    tencate|staircase)
      # E1-E3 ("EXPERIMENT CELLS TAU" runs of TC_RUNS); staircase: E1-E4 with half-way bounce-back grains
      # (particles.surface = "bounce_back", C_v 2; SC_RUNS)
      if [ $stage = tencate ]; then
        mapfile -t R < <(runs "${TC_RUNS:-E1 12 1.0;E2 12 0.7;E3 12 0.58;E1 16 1.0;E2 16 0.7;E3 16 0.58}")
        extra=(); s=${TC_S:-100}
      else
        mapfile -t R < <(runs "${SC_RUNS:-E1 12 1.0;E2 12 0.7;E3 12 0.58;E4 12 0.53;E1 16 1.0;E2 16 0.7;E3 16 0.58;E4 16 0.55}")
        extra=(particles.surface=bounce_back particles.virtual_mass=2); s=${SC_S:-100}
      fi
      for r in "${R[@]}"; do
        set -- $r
        t $s python3 tools/ten_cate.py $2 $3 "${extra[@]}" --experiment $1 --device $D 2>&1 \
          | grep -v "^Module\|^Warp\|^   \|  t = " | tail -4
      done | tee "$OUT/$stage.txt" ;;
    arrays) # simple, body- and face-centred sphere arrays against the dilute lattice-sum drag
            t ${ARR_S:-150} python3 tools/cubic_arrays.py ${ARR_KINDS:-sc,bcc,fcc} 0.027 ${ARR_CPD:-16} --device $D 2>&1 \
              | grep "cells/d" | tee "$OUT/arrays.txt" ;;
    mpi) # two MPI ranks sharing one GPU against one rank, bit for bit (tools/mpi_identity.py), per case
         mpi_env
         python3 -c "from mpi4py import MPI; print(MPI.Get_library_version().splitlines()[0])"
         python3 -c "from warp_lbmdem.distributed import cuda_aware_mpi; print('cuda-aware MPI:', cuda_aware_mpi())"
         for c in "duct fp32 lattice" "bedcli fp32 lattice" "bedcli fp32 fluid" "bedcli fp16 fluid" "ring fp32 fluid"; do
           t ${MPI_S:-100} $MPIEXEC -n 2 python3 tools/mpi_identity.py $c 1 $D 2>&1 | grep identical
         done | tee "$OUT/mpi_identity.txt" ;;
    mpi_bench) # bench lbm on one rank and on two ranks sharing the GPU (strong at 256³ and 384³, weak at 256³,
               # and with the halo staged through the host: LBMDEM_MPI_CUDA_AWARE=0)
               mpi_env
               for n in 256 384; do
                 t ${MPIB_S:-90} $L bench lbm --size $n --device $D --json > "$OUT/lbm_1rank_$n.json" 2>/dev/null
                 t ${MPIB_S:-90} $MPIEXEC -n 2 $L bench lbm --size $n --device $D --json > "$OUT/lbm_2ranks_$n.json" 2>/dev/null
               done
               t ${MPIB_S:-90} $MPIEXEC -n 2 $L bench lbm --size 256 --weak --device $D --json \
                 > "$OUT/lbm_2ranks_weak_256.json" 2>/dev/null
               t ${MPIB_S:-90} env LBMDEM_MPI_CUDA_AWARE=0 $MPIEXEC -n 2 $L bench lbm --size 256 --device $D --json \
                 > "$OUT/lbm_2ranks_256_staged.json" 2>/dev/null
               head -c 600 "$OUT/lbm_2ranks_256.json"; echo ;;
    help|-h|--help) sed -n '2,10p' "$0" | cut -c3-; echo "stages:" $STAGES; continue ;;
    *) echo "unknown stage $stage; stages:" $STAGES >&2; exit 2 ;;
  esac
  echo "== stage $stage: $(( $(date +%s) - t0 )) s"
done
