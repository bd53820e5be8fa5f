# Cambridge Landmarks, the paper's settings (ResNet features of 341x256 images, SGD, lr 1e-3 -> 1e-5
# geometric). The official frames are already subsampled (about 2 Hz), so windows take every frame.
# Usage: transcamp train --config cambridge --set data.root=PATH/Cambridge --set data.scene=KingsCollege
# Where it differs from the best found here (none of it measured on Cambridge): no anchors (best: the
# room or orbit preset, chosen on the synthetic room and on phone videos), the Huber loss (best:
# loss.rho=l1) and edges that start at the identity (best: graph.two_view=true; both chosen on fox and
# kitti_seq1). `transcamp map` chooses among the presets on a scene's own validation sequence (docs/mapping.md).
data:
  format: cambridge
  root: data/cambridge
  scene: KingsCollege
backbone:
  name: resnet34
  weights: imagenet
  short_side: 256
graph:
  window: 8
  skip: 1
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
