#!/bin/bash
# a one-step student of the stochastic (eta 1) teacher path, same head and trials, at 0.8 s (3e3decc)
cd /work/wt_pul3
export PYTHONPATH=/work/wt_pul3/src
D=/work/runs/ls_contact/battery
nice -n 19 .venv/bin/python benchmarks/sampler_study.py $D/perturbed_force_contact/seed0/ckpt/policy \
  --data $D/data/full_teleop_perturb3mm_until_contact.zarr --task battery --out /work/runs/sampler08/battery_eta1_prefix8 \
  --distill-method direct --teacher-eta 1 --distill-timesteps 45 --distill-steps 3000 --distill-pairs 24576 \
  --distill-prefix-steps 8 --distill-tail-weight 0.1 --replan-period 0.8 \
  --variants consistency1
echo "sampler exit $?"
