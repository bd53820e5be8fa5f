# Oxford RobotCar (LOOP or FULL, as MapNet defines them), the paper's settings (ResNet features,
# SGD, lr 1e-3 -> 1e-5 geometric). Stereo-centre frames at 16 Hz: windows of 8 take every 5th frame.
# Usage: transcamp train --config robotcar --set data.root=PATH/robotcar --set data.scene=loop
# Where it differs from the best found here (none of it measured on RobotCar): no anchors (best: the
# drive preset, --set preset=drive, chosen on kitti_seq1), the Huber loss (best: loss.rho=l1) and edges
# that start at the identity (best: graph.two_view=true; both chosen on fox and kitti_seq1).
data:
  format: robotcar
  root: data/robotcar
  scene: loop
backbone:
  name: resnet34
  weights: imagenet
  short_side: 256
graph:
  window: 8
  skip: 5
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
  steps: 50000
  batch: 8
  eval_every: 2000
  checkpoint_every: 1000
  log_every: 50
  amp: true
