# The fox capture (instant-ngp's sample: 67 phone-video frames, NeRF transforms.json, scene units):
# every 4th frame is test (indices 3, 7, 11, ...). scripts/get_data.sh puts it in data/fox; run from
# the project root:
#   transcamp train --config fox --out runs/fox
# The settings for any small capture of your own (README, "Your own capture"):
#   transcamp train --config fox --set data.format=colmap --set data.root=PATH --out runs/mine
# The orbit preset (transcamp/configs/presets/orbit.yaml): triangulated anchors, the start alone at
# prediction. The fox spec (transcamp/bench/captures/fox.yaml) adds MAGSAC at 1 px, chosen on fox alone;
# `transcamp map` chooses among the presets on a capture's own validation split (docs/mapping.md).
preset: orbit
data:
  format: nerf
  root: data/fox
  split_every: 4
backbone:
  name: efficientnet_lite0
  weights: imagenet
  short_side: 256
# the benchmark's settings (BENCHMARKS.md, "The command's flags"): training windows every 3rd training frame
# (k - 1 under the every-4th split: as far apart as consecutive test frames), query windows of consecutive
# frames (localize.skip), the L1 loss and 1200 steps; for another split set graph.skip to k - 1, or let
# `transcamp map` space the windows itself
graph:
  window: 4
  skip: 3
  max_keypoints: 1024
  long_side: 640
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
