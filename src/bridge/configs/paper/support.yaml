# Stage 2 at the paper's sizes: base expert and shared encoder frozen; support adapter phi_s and
# the smaller U-Net [96, 192, 384] on the support episodes' desired actions.
stage: support
policy:
  mode: rgb
  encoder: {weights: facebook/dinov2-small, image_size: 518}
  support:
    head: {down_dims: [96, 192, 384]}
    target: desired
    reads: latent
train:
  batch_size: 64
  epochs: 300
  precision: auto
  num_workers: 8
  checkpoint_every_steps: 2000
# used when the support episodes record no stiffness in their metadata
support_stiffness: [1000.0, 1000.0, 1000.0, 30.0, 30.0, 30.0]
