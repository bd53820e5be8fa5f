# The built-in synthetic scene, tuned to train in a minute or two on a laptop CPU.
# Render it first:  transcamp synth --out data/synth
# Then:             transcamp train --config synth --out runs/synth
#
# Chosen on the synthetic scene (seeds 0-2, 4 x 100 frames, held-out sequence 4; see
# docs/training.md "Synthetic-scene settings"): two-view edge initialisation, and regularisation
# for a 300-frame training set (weight decay, dropout, augmented feature copies). Reversed
# training windows and anchors (each node starts from its most similar training frames, matched
# with them two-view, its centre where their rays meet) were chosen on validation walks
# (docs/training.md, "Levers on the synthetic scene", "Anchors", "Triangulated anchors"): the `room`
# preset (transcamp/configs/presets/room.yaml) holds them.
preset: room
data:
  format: 7scenes
  root: data/synth
backbone:
  name: efficientnet_lite0
  weights: imagenet
  short_side: 256
  augment_copies: 4   # cached features of 4 photometrically jittered copies of each training image
graph:
  window: 8
  skip: 1
  max_keypoints: 512
  long_side: 341
  two_view: true      # edges start from the essential-matrix relative pose (intrinsics are known)
model:
  variant: transcamp
  hidden_dim: 64
  heads: 4
  mpnn_layers: 1
  graph_layers: 2
  temporal_layers: 1
optim:
  name: adamw
  lr_start: 1.0e-3
  lr_end: 1.0e-5
  weight_decay: 0.1
train:
  steps: 500         # chosen on the validation walks (docs/training.md, "Triangulated anchors")
  batch: 8
  eval_every: 250
  checkpoint_every: 250
  log_every: 50
  threads: 1        # the model is tiny: one CPU thread is faster than several (no sync overhead)
