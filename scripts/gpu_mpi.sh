#!/usr/bin/env bash
# Two MPI ranks sharing one GPU: the CUDA halo path (docs/distributed.md). Run from the repository root with
# warp-lang importable and mpi4py + the MPICH wheel installed in $MPISITE; results to $OUT.
# The wheels for a machine without a package registry (Python 3.12), made where pip reaches PyPI:
#   pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#     --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl/mpi mpi4py mpich
# and there: python3 -m pip install --no-deps --no-index --target ~/mpisite .whl/mpi/*.whl
export PYTHONPATH=${MPISITE:-$HOME/mpisite}:$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
MPIEXEC=${MPISITE:-$HOME/mpisite}/bin/mpiexec
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
python3 -c "from mpi4py import MPI; print(MPI.Get_library_version().splitlines()[0])"
python3 -c "from warp_lbmdem.distributed import cuda_aware_mpi; print('cuda-aware MPI:', cuda_aware_mpi())"
for c in "duct fp32 lattice" "bedcli fp32 lattice" "bedcli fp32 fluid" "bedcli fp16 fluid" "ring fp32 fluid"; do
  timeout 120 $MPIEXEC -n 2 python3 scripts/mpi_identity.py $c 1 cuda:0 2>&1 | grep identical
done | tee "$OUT/mpi_identity_cuda.txt"
for n in 256 384; do
  timeout 120 python3 -m warp_lbmdem.cli bench lbm --size $n --device cuda:0 --json > "$OUT/lbm_1rank_$n.json" 2>/dev/null
  timeout 120 $MPIEXEC -n 2 python3 -m warp_lbmdem.cli bench lbm --size $n --device cuda:0 --json > "$OUT/lbm_2ranks_$n.json" 2>/dev/null
done
timeout 120 $MPIEXEC -n 2 python3 -m warp_lbmdem.cli bench lbm --size 256 --weak --device cuda:0 --json > "$OUT/lbm_2ranks_weak_256.json" 2>/dev/null
LBMDEM_MPI_CUDA_AWARE=0 timeout 120 $MPIEXEC -n 2 python3 -m warp_lbmdem.cli bench lbm --size 256 --device cuda:0 --json > "$OUT/lbm_2ranks_256_staged.json" 2>/dev/null
head -c 600 "$OUT"/lbm_2ranks_256.json; echo
