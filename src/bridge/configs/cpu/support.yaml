# Stage 2 (base frozen) for the CPU sim benchmark: low-dim mode (scene-state tokens instead of DINOv2 images),
# a small encoder (D = 64) and U-Net, fp32; a few minutes on 2 cores.
stage: support
policy:
  mode: lowdim
  encoder: {dim: 64, n_heads: 4, n_queries: 4, perceiver_blocks: 1, weights: null, scene_dim: 0}
  base:
    adapter: {n_tokens: 4, n_blocks: 1, n_heads: 4}
    head: {down_dims: [32, 64, 128], step_embed_dim: 32, ddim_eta: 1.0}
    gains: {profile: teleop}
  # The support expert as wide as the base's head and reading (Z_vision, Z_state) through its own adapter
  # (the paper's inference equation) rather than the frozen base adapter's Z_latent: alone from its
  # start on pulley at 2500 steps, [24, 48, 96] reading Z_latent routed 0 of 50 trials (2 training seeds), [32, 64, 128]
  # reading Z_latent 20 of 50, [32, 64, 128] reading raw 34 of 50; on pipe it is less steady between
  # training seeds (5 and 26 of 30) (`benchmarks/support_study.py`, docs/experiments.md, "The support expert").
  support:
    adapter: {n_tokens: 4, n_blocks: 1, n_heads: 4}
    head: {down_dims: [32, 64, 128], ddim_eta: 1.0}
    reads: raw
  router: {dim: 64, hidden: 64}
# Rotations normalised over their fitted range: with rot6d left as is (UMI's convention) these small
# heads missed the ~0.01 rad the tasks need and drifted off the path in closed loop (docs/experiments.md).
sampler: {action_rot6d: range}
train:
  batch_size: 64
  epochs: 300
  max_steps: 1000
  precision: fp32
  checkpoint_every_steps: 500
  val_every_steps: 500
  optim: {warmup_steps: 100, schedule: constant}
  logging: {every_steps: 25}
support_stiffness: [1000.0, 1000.0, 1000.0, 30.0, 30.0, 30.0]
