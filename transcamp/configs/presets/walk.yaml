# walk: a camera walked along a scene (the roof capture: a video along a roof's parapet over a town).
# orbit's triangulated anchors, with two-view geometry by LO-RANSAC at 1 px instead of 2 (BENCHMARKS.md, "The
# two-view estimator"), and the anchors' rays weighted by the graph where they meet (anchor_ray_weights
# learned), the start alone at prediction: chosen on roof's validation split, three seeds, against the fixed
# weights at correction scales 0, 0.5 and 1 (BENCHMARKS.md, "Learned ray weights").
graph:
  threshold: 1.0
  two_view: true   # the anchors' pairs need their two-view poses (without, the start is the anchor's pose)
model:
  anchor: retrieval
  anchor_geometry: true
  anchor_votes: 5
  anchor_triangulate: 8
  anchor_ray_sigma_deg: 1.0
  dropout: 0.1
  anchor_ray_weights: learned
  correction_scale: 0.0
train:
  anchor_exclude: 0
