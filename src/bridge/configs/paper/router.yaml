# Stage 3: kNN pseudo-labels on the frozen base Z_latent (k = 16, epsilon = 0.75, privileged pose
# for labelling only), distilled into the router with BCE.
stage: router
policy:
  mode: rgb
  encoder: {weights: facebook/dinov2-small, image_size: 518}
router:
  knn: {k: 16, epsilon: 0.75, eta_rho: 0.0, use_privileged: true, precision: auto}
  steps: 5000
  batch_size: 256
  lr: 1.0e-3
  targets: future
train:
  precision: auto
  num_workers: 8
