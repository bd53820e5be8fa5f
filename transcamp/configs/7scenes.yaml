# 7Scenes, the paper's settings (Li & Ling, Sec. 5.1): ImageNet ResNet features of 341x256 images
# (mean pixel subtracted), SGD without dropout, learning rate annealed geometrically 1e-3 -> 1e-5.
# Window length and skip are not given in the paper; 8 frames, every 3rd (0.8 s at 30 Hz) is ours.
# Usage: transcamp train --config 7scenes --set data.root=PATH/7scenes --set data.scene=chess
# Where it differs from the best found here (none of it measured on 7-Scenes): no anchors (best: the
# room preset, --set preset=room, chosen on the synthetic room's walks), the Huber loss (best: loss.rho=l1)
# and edges that start at the identity (best: graph.two_view=true; both chosen on fox and kitti_seq1).
# `transcamp map` chooses among the presets on a scene's own validation sequence (docs/mapping.md).
data:
  format: 7scenes
  root: data/7scenes
  scene: chess
backbone:
  name: resnet34
  weights: imagenet
  short_side: 256
graph:
  window: 8
  skip: 3
  features: sift
  max_keypoints: 1024
  long_side: 640
model:
  variant: transcamp
  hidden_dim: 256
  heads: 4
  mpnn_layers: 2
  graph_layers: 2
  temporal_layers: 2
  dropout: 0.0
loss:
  alpha: 1.0
  alpha_t: 1.0
  beta: 1.0
  beta_t: 1.0
  rho: huber
  edge_supervision: consistency
optim:
  name: sgd
  lr_start: 1.0e-3
  lr_end: 1.0e-5
  momentum: 0.9
train:
  steps: 30000
  batch: 8
  eval_every: 2000
  checkpoint_every: 1000
  log_every: 50
  amp: true
