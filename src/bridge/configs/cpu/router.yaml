# Stage 3 (kNN labels + router) for the CPU sim benchmark: low-dim mode (scene-state tokens instead of DINOv2 images),
# a small encoder (D = 64) and U-Net, fp32; a few minutes on 2 cores.
stage: router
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
router:
  # Measured on the demo's battery data (docs/experiments.md): without centring every base latent lies
  # within epsilon = 0.75 of the support bank; with the privileged start pose the labels reproduce
  # bank membership and the router reached 0.0 validation recall, against 0.986 centred without it.
  knn: {k: 16, epsilon: 0.75, eta_rho: 0.0, use_privileged: false, center: true, precision: auto}
  steps: 1000
  batch_size: 256
  lr: 1.0e-3
  warmup_steps: 50
