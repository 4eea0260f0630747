#!/usr/bin/env bash
# repeats of the small stochastic-path recipe on the same head, distillation seeds 1 and 2, one per core
cd WORKTREE
export PYTHONPATH=WORKTREE/src
D=/work/runs/cpu_battery/battery
for S in 1 2; do
  .venv/bin/python benchmarks/sampler_study.py $D/ckpt/teleop/policy \
    --data $D/data/full_teleop.zarr --task battery --out /work/runs/samp_b0_small_s$S \
    --distill-method direct --teacher-eta 1 --distill-timesteps 45 --distill-steps 3000 --distill-pairs 24576 \
    --distill-prefix-steps 8 --distill-tail-weight 0.1 --replan-period 0.8 --distill-seed $S \
    --variants consistency1 > /work/runs/samp_s$S.log 2>&1 &
done
wait
echo "done $(date)"
