# orbit: a camera circling or facing an object (phone videos of a figure: the fox and bird captures).
# Triangulated anchors (docs/model.md, "Anchors"): each frame starts from its 5 most similar training
# frames, turned by the two-view rotation, its centre where the rays from the 8 most similar meet, robustly
# to wrong rays (Cauchy scale 1 deg); at prediction the learned correction is off (the start alone).
# Training anchors may be a frame's own neighbours (anchor_exclude 0), as test frames of an every-k-th
# protocol sit next to training frames; dropout 0.1 in the MPNN, graph and temporal layers.
# Chosen on the validation splits of fox, roof and bird (BENCHMARKS.md, "Anchors per capture", "Dropout",
# "The learned correction and the meeting of the rays"); the bird capture's spec is this preset (and its windows' skip).
graph:
  two_view: true   # the anchors' pairs need their two-view poses (without, the start is the anchor's pose)
model:
  anchor: retrieval
  anchor_geometry: true
  anchor_votes: 5
  anchor_triangulate: 8
  anchor_ray_sigma_deg: 1.0
  dropout: 0.1
  correction_scale: 0.0
train:
  anchor_exclude: 0
