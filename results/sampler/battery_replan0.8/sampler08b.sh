#!/bin/bash
# the sampler study's DDIM 50 eta-0 variant on the same checkpoint and trials (3e3decc)
cd /work/wt_pul3
export PYTHONPATH=/work/wt_pul3/src
D=/work/runs/ls_contact/battery
nice -n 19 .venv/bin/python benchmarks/sampler_study.py $D/perturbed_force_contact/seed0/ckpt/policy \
  --data $D/data/full_teleop_perturb3mm_until_contact.zarr --task battery --out /work/runs/sampler08/battery_prefix8 \
  --replan-period 0.8 --variants ddim16,ddim16_eta0,ddim50_eta0,ddim8,ddim4,consistency1
echo "sampler exit $?"
