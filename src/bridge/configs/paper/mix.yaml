# Baseline "naive mix": the base architecture on handheld (observed) and support (desired) data
# mixed in one dataset.
stage: mix
policy:
  mode: rgb
  encoder: {weights: facebook/dinov2-small, image_size: 518}
  base: {target: observed, gains: {profile: high}}
  support: null
  router: null
  name: mix
train: {batch_size: 64, epochs: 300, precision: auto, num_workers: 8, checkpoint_every_steps: 2000}
