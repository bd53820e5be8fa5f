# bird: phone video circling a bird figurine, 184 frames at 544x960, LLFF poses_bounds.npy with the
# COLMAP model sparse/0 (the reader takes each image's intrinsics from it). Scene units. Protocol
# of the benchmark (BENCHMARKS.md): frames sorted by file name, every 8th is test: 161 train / 23 test.
name: bird
format: llff
root: bird
split: {every: 8}
config: fox
# the orbit preset (transcamp/configs/presets/orbit.yaml); the fox config's windows are for its every-4th split:
# every 8th here, so training windows take every 7th training frame (k - 1)
preset: orbit
overrides: [graph.skip=7]
# triangulated anchors (docs/model.md, "Anchors"), chosen on this capture's validation split against
# the plain network (BENCHMARKS.md, "Anchors per capture"); every-k-th test frames sit next to training
# frames, so training anchors may be the frame's own neighbours (anchor_exclude 0)
# dropout 0.1 in the MPNN, graph and temporal layers: chosen on the validation splits of fox, roof and bird against 0, 0.2
# and 0.3 (BENCHMARKS.md, "Dropout"; it made kitti_seq1's validation worse: kitti keeps 0)
# the anchors' rays meet robustly (model.anchor_ray_sigma_deg 1): chosen on the validation splits of fox,
# roof, bird and the synthetic walks against least squares and 0.5-10 deg; then the learned correction
# switched off at prediction (model.correction_scale 0: the anchors' start alone), chosen on this capture's
# validation split, two seeds, against 0.5 and 1 (scripts/choose_correction.py; BENCHMARKS.md, "The learned correction")
recall:
  translation: 0.25
  rotation_deg: 5.0
  note: "0.25 scene units and 5 deg: about one frame step of the video (median 0.20 su apart)"
validation: {every: 8}
