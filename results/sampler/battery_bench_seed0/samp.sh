#!/usr/bin/env bash
# issue 18.2: a one-evaluation student of the stochastic path of the cpu bench's battery teleop base (seed 0)
cd WORKTREE
export PYTHONPATH=WORKTREE/src
D=/work/runs/cpu_battery/battery
until grep -q '"battery/train/teleop"' /work/runs/cpu_battery/ledger.json; do sleep 30; done
echo "start $(date)"
nice -n 19 .venv/bin/python benchmarks/sampler_study.py $D/ckpt/teleop/policy \
  --data $D/data/full_teleop.zarr --task battery --out /work/runs/samp_b0 \
  --distill-method direct --teacher-eta 1 --distill-timesteps 45 --distill-steps 6000 --distill-pairs 49152 \
  --distill-prefix-steps 8 --distill-tail-weight 0.1 --replan-period 0.8 \
  --variants ddim16,consistency1
echo "sampler exit $? $(date)"
