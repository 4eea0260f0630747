# Stage 1 for the CPU sim benchmark: low-dim mode (scene-state tokens instead of DINOv2 images),
# a small encoder (D = 64) and U-Net, fp32; a few minutes on 2 cores.  ddim_eta 1: stochastic DDIM,
# measured 3x smaller first-action error than deterministic DDIM for these undertrained heads.
# Constant LR after warm-up: at 2000 steps a cosine to zero left the teleop head at validation loss
# 0.0305 against 0.0209 with a constant rate (battery, docs/experiments.md); EMA does the averaging.
stage: base
policy:
  mode: lowdim
  encoder: {dim: 64, n_heads: 4, n_queries: 4, perceiver_blocks: 1, weights: null, scene_dim: 0}
  base:
    adapter: {n_tokens: 4, n_blocks: 1, n_heads: 4}
    head: {down_dims: [32, 64, 128], step_embed_dim: 32, ddim_eta: 1.0}
    gains: {profile: teleop}
  support:
    adapter: {n_tokens: 4, n_blocks: 1, n_heads: 4}
    head: {down_dims: [24, 48, 96], ddim_eta: 1.0}
  router: {dim: 64, hidden: 64}
# Rotations normalised over their fitted range: with rot6d left as is (UMI's convention) these small
# heads missed the ~0.01 rad the tasks need and drifted off the path in closed loop (docs/experiments.md).
sampler: {action_rot6d: range}
train:
  batch_size: 64
  epochs: 300
  max_steps: 1500
  precision: fp32
  checkpoint_every_steps: 500
  val_every_steps: 500
  optim: {warmup_steps: 100, schedule: constant}
  logging: {every_steps: 25}
