#!/bin/bash
# the cpu_pulley bench's handheld base (training seed 0, 5000 steps) continued to 10000 steps, then evaluated at 0.8 s
cd /work/main
export OMP_NUM_THREADS=1
D=/work/runs/pulley_base10k
nice -n 19 .venv/bin/python -m bridge train base --config $D/seed0/config.yaml --data /work/runs/cpu_pulley/pulley/data/base.zarr \
  --out $D/seed0 --resume --steps 10000 --threads 1 && \
nice -n 19 .venv/bin/python -m bridge eval $D/seed0/policy --task pulley --trials 5 --method base_handheld --replan-period 0.8 \
  --workers 1 --seed 0 --out $D/seed0_eval08.json
echo "exit $?"
