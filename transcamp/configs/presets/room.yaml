# room: separate walks through a room, the test walks apart from the training ones (7-Scenes-like; the
# synthetic scene, whose config names this preset). orbit's triangulated anchors: pose parts start at the
# pose of the most similar training frames, turned by the two-view rotation of the pair, the centre where
# the rays from the 8 most similar meet (robustly to wrong ones), and at prediction the start alone. But a
# training anchor leaves out the 2 frames either side in the frame's own walk (a test frame has no
# training frame beside it), dropout 0.2 (the paper trains without dropout on far more data; 300 frames
# overfit) and half the training windows run backwards (test walks may pass the other way). Chosen on the
# synthetic scene's validation walks (docs/training.md, "Levers on the synthetic scene": "Anchors",
# "Triangulated anchors", "Robust ray intersection", "Shrinking the correction"); not measured on 7-Scenes.
graph:
  two_view: true   # the anchors' pairs need their two-view poses (without, the start is the anchor's pose)
model:
  anchor: retrieval
  anchor_geometry: true
  anchor_votes: 5
  anchor_triangulate: 8
  anchor_ray_sigma_deg: 1.0
  dropout: 0.2
  correction_scale: 0.0
train:
  anchor_exclude: 2
  reverse_windows: 0.5
