# Baseline: base architecture on full-teleop desired actions (CPU image benchmark sizes): wrist-camera images through the
# DINOv2 ViT-S/14 architecture (transformers' Dinov2Model) shrunk to what 2 CPU cores train, at random
# init (no pretrained DINOv2 at this size; nothing is downloaded), fine-tuned at the policy's rate.
# Images of any size (56-px sim frames, 224-px UMI frames) are resized to image_size by the sampler
# and at run time by the saved processor; nothing but poses, gripper width and camera0_rgb is read
# (no scene_state: a UMI dataset.zarr trains as it is).  Heads and rot6d scaling as configs/cpu.
stage: teleop
policy:
  mode: rgb
  name: teleop
  encoder:
    weights: null
    image_size: 56
    dim: 64
    n_heads: 4
    n_queries: 8
    perceiver_blocks: 1
    freeze: false
    dino_overrides: {hidden_size: 64, num_hidden_layers: 2, num_attention_heads: 4, intermediate_size: 128,
                     patch_size: 14}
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
  optim: {warmup_steps: 100, schedule: constant, encoder_lr: 5.0e-4}
  logging: {every_steps: 25}
