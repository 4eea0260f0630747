# Baseline: the base architecture trained on full-teleop episodes' desired actions.
stage: teleop
policy:
  mode: rgb
  encoder: {weights: facebook/dinov2-small, image_size: 518}
  base: {target: desired, gains: {profile: teleop}}
  support: null
  router: null
  name: teleop
train: {batch_size: 64, epochs: 300, precision: auto, num_workers: 8, checkpoint_every_steps: 2000}
