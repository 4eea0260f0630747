# Stage 1 at the paper's sizes (appendix table): DINOv2 ViT-S/14 at 518 px (fine-tuned at 5e-5),
# Perceiver-IO adapter, base U-Net [128, 256, 512], 300 epochs, batch 64, bf16, for a GPU.
stage: base
policy:
  mode: rgb
  encoder: {weights: facebook/dinov2-small, image_size: 518, dim: 384, lr: 5.0e-5}
  base:
    head: {down_dims: [128, 256, 512], kernel_size: 5, n_groups: 8, step_embed_dim: 32}
    gains: {profile: teleop}
    target: observed
train:
  batch_size: 64
  epochs: 300
  precision: auto
  num_workers: 8
  checkpoint_every_steps: 2000
  optim: {lr: 5.0e-4, encoder_lr: 5.0e-5, betas: [0.95, 0.999], eps: 1.0e-8, weight_decay: 1.0e-6, warmup_steps: 1000, grad_clip: 1.0}
