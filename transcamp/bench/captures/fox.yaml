# fox: hand-held phone video of a fox figure on a table (instant-ngp sample), NeRF transforms.json,
# COLMAP poses in scene units. Protocol of the benchmark (BENCHMARKS.md): frames sorted by file name,
# every 4th frame is test (indices 3, 7, 11, ...).
name: fox
format: nerf
root: fox
split: {every: 4}
config: fox
# the orbit preset (transcamp/configs/presets/orbit.yaml):
preset: orbit
# triangulated anchors (docs/model.md, "Anchors"), chosen on this capture's validation split against
# the plain network (BENCHMARKS.md, "Anchors per capture"); every-k-th test frames sit next to training
# frames, so training anchors may be the frame's own neighbours (anchor_exclude 0)
# dropout 0.1 in the MPNN, graph and temporal layers: chosen on the validation splits of fox, roof and bird against 0, 0.2
# and 0.3 (BENCHMARKS.md, "Dropout"; it made kitti_seq1's validation worse: kitti keeps 0)
# two-view geometry by USAC_MAGSAC at 1 px, not the default LO-RANSAC at 2 px: chosen on the validation split
# against LO-RANSAC at 1 and 2 px (BENCHMARKS.md, "The two-view estimator")
# the anchors' rays meet robustly (model.anchor_ray_sigma_deg 1): chosen on the validation splits of fox,
# roof, bird and the synthetic walks against least squares and 0.5-10 deg; then the learned correction
# switched off at prediction (model.correction_scale 0: the anchors' start alone), chosen on this capture's
# validation split, two seeds, against 0.5 and 1 (scripts/choose_correction.py; BENCHMARKS.md, "The learned correction")
# this capture's own, over the preset: MAGSAC at 1 px
overrides: [graph.ransac=magsac, graph.threshold=1.0]
recall:
  translation: 0.25
  rotation_deg: 5.0
  note: "0.25 scene units and 5 deg: about one frame of the hand-held video (median 0.29 su apart)"
validation: {every: 4}
