# drive: a camera on a car (the kitti_seq1 capture). Anchors for the rotation only: each start is the
# anchor's rotation turned by the two-view rotation, averaged over the 5 most similar training frames, and
# the centre is regressed as the plain network regresses it (anchor_translation regressed: along a road
# the anchors' rays are nearly parallel, so their meeting point is ill posed); the learned rotation
# correction is off at prediction. Chosen on kitti_seq1's validation split, two seeds (BENCHMARKS.md,
# "kitti_seq1: the rotation from the anchors, the centre regressed"); dropout stays 0 (0.1 made kitti_seq1's
# validation worse, BENCHMARKS.md, "Dropout").
graph:
  two_view: true   # the anchors' pairs need their two-view rotations (without, the anchor's own)
model:
  anchor: retrieval
  anchor_geometry: true
  anchor_votes: 5
  anchor_translation: regressed
  correction_scale: 0.0
train:
  anchor_exclude: 0
