# Baseline: base architecture on full-teleop desired actions (CPU sim benchmark sizes).
stage: teleop
policy:
  mode: lowdim
  name: teleop
  encoder: {dim: 64, n_heads: 4, n_queries: 4, perceiver_blocks: 1, weights: null, scene_dim: 0}
  base:
    adapter: {n_tokens: 4, n_blocks: 1, n_heads: 4}
    head: {down_dims: [32, 64, 128], ddim_eta: 1.0}
    gains: {profile: teleop}
    target: desired
  support: null
  router: null
# Rotations normalised over their fitted range: with rot6d left as is (UMI's convention) these small
# heads missed the ~0.01 rad the tasks need and drifted off the path in closed loop (docs/experiments.md).
sampler: {action_rot6d: range}
train:
  batch_size: 64
  max_steps: 1500
  precision: fp32
  checkpoint_every_steps: 500
  val_every_steps: 500
  optim: {warmup_steps: 100, schedule: constant}
  logging: {every_steps: 25}
