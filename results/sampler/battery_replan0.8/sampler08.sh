#!/bin/bash
# the sampler study on the battery teleop base (contact-gated 3 mm, force, 5000 steps; 29/30 at 0.8 s) at 0.8 s
cd /work/wt_samp
export PYTHONPATH=/work/wt_samp/src
D=/work/runs/ls_contact/battery
nice -n 19 .venv/bin/python benchmarks/sampler_study.py $D/perturbed_force_contact/seed0/ckpt/policy \
  --data $D/data/full_teleop_perturb3mm_until_contact.zarr --task battery --out /work/runs/sampler08/battery_prefix8 \
  --distill-method direct --teacher-eta 0 --distill-timesteps 45 --distill-steps 6000 --distill-pairs 49152 \
  --distill-prefix-steps 8 --distill-tail-weight 0.1 --replan-period 0.8 \
  --variants ddim16,ddim16_eta0,ddim8,ddim4,consistency1
echo "sampler exit $?"
