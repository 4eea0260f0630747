#!/usr/bin/env bash
# the same head, the smaller distillation of results/sampler/battery_replan0.8/eta1_student (24576 pairs, 3000 steps)
cd WORKTREE
export PYTHONPATH=WORKTREE/src
D=/work/runs/cpu_battery/battery
echo "start $(date)"
.venv/bin/python benchmarks/sampler_study.py $D/ckpt/teleop/policy \
  --data $D/data/full_teleop.zarr --task battery --out /work/runs/samp_b0_small \
  --distill-method direct --teacher-eta 1 --distill-timesteps 45 --distill-steps 3000 --distill-pairs 24576 \
  --distill-prefix-steps 8 --distill-tail-weight 0.1 --replan-period 0.8 \
  --variants consistency1
echo "sampler exit $? $(date)"
