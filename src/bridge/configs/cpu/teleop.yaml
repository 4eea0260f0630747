# Baseline: base architecture on full-teleop desired actions (CPU sim benchmark sizes).
stage: teleop
policy:
  mode: lowdim
  name: teleop
  # The EE-frame force in the state: a teleoperated expert runs on the robot, which measures it, and
  # in a push the command leads the pose by up to ~13 mm, which only the force tells it.  Pipe, on
  # the bench's data and trials (learning study, seeds 0, 1): 16/30 with it against 7/30 without at
  # 10000 steps (13 won, 4 lost, p = 0.049), pushes that stop short 2 against 9.  Battery, the `cpu`
  # bench at three training seeds: 67/90 against 70/90 (15 won, 18 lost, p = 0.73), no difference
  # (docs/experiments.md, "What limits the pipe teleop base").  The paper's state has no force; the
  # handheld base and the naive mix (trained on handheld data, which has none) keep it that way.
  use_force: true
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
