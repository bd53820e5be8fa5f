# The kitti_seq1 capture (frames 0-50 of KITTI odometry sequence 06, left grey camera, metres):
# every 5th frame is test (indices 4, 9, 14, ...). scripts/get_data.sh puts it in data/kitti_seq1;
# run from the project root:
#   transcamp train --config kitti --out runs/kitti
# For another drive: --set data.root=PATH (a folder with poses.txt, calib.txt and image_0/).
# The drive preset (transcamp/configs/presets/drive.yaml): anchors for the rotation, the centre regressed.
preset: drive
data:
  format: kitti
  root: data/kitti_seq1
  split_every: 5
backbone:
  name: efficientnet_lite0
  weights: imagenet
  short_side: 256
# the benchmark's settings (BENCHMARKS.md, "The command's flags"): training windows every 4th training frame
# (k - 1 under the every-5th split: as far apart as consecutive test frames), query windows of consecutive
# frames (localize.skip), the L1 loss and 1200 steps; for another split set graph.skip to k - 1, or let
# `transcamp map` space the windows itself
graph:
  window: 4
  skip: 4
  max_keypoints: 1024
  long_side: 1226
model:
  variant: transcamp
  hidden_dim: 128
  heads: 4
  mpnn_layers: 1
  graph_layers: 2
  temporal_layers: 1
optim:
  name: adamw
  lr_start: 1.0e-3
  lr_end: 1.0e-5
  weight_decay: 1.0e-4
loss:
  rho: l1
localize:
  skip: 1
train:
  steps: 1200
  batch: 8
  eval_every: 200
  checkpoint_every: 200
  log_every: 20
