# walk: a camera walked along a scene (the roof capture: a video along a roof's parapet over a town).
# orbit's triangulated anchors, with two-view geometry by LO-RANSAC at 1 px instead of 2 and half the
# learned correction at prediction (correction_scale 0.5), both chosen on roof's validation split
# (BENCHMARKS.md, "The two-view estimator", "The learned correction and the meeting of the rays").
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
  correction_scale: 0.5
train:
  anchor_exclude: 0
