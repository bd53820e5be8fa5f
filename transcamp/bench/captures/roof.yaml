# roof: nerfstudio video walking along a roof's parapet over a town, 302 frames at 480x270 (the
# transforms.json intrinsics are stated for 1920x1080; the reader scales them to the files).
# COLMAP poses in scene units (about 0.27 su per frame). Protocol of the benchmark (BENCHMARKS.md):
# frames sorted by file name, every 8th frame is test (indices 7, 15, ...): 265 train / 37 test.
name: roof
format: nerf
root: roof
split: {every: 8}
config: fox
# the walk preset (transcamp/configs/presets/walk.yaml); the fox config's windows are for its every-4th split:
# every 8th here, so training windows take every 7th training frame (k - 1)
preset: walk
overrides: [graph.skip=7]
# triangulated anchors (docs/model.md, "Anchors"), chosen on this capture's validation split against
# the plain network (BENCHMARKS.md, "Anchors per capture"); every-k-th test frames sit next to training
# frames, so training anchors may be the frame's own neighbours (anchor_exclude 0)
# dropout 0.1 in the MPNN, graph and temporal layers: chosen on the validation splits of fox, roof and bird against 0, 0.2
# and 0.3 (BENCHMARKS.md, "Dropout"; it made kitti_seq1's validation worse: kitti keeps 0)
# two-view geometry by the default LO-RANSAC at 1 px, not 2: chosen on the validation split against 2 px and
# USAC_MAGSAC at 1 px (BENCHMARKS.md, "The two-view estimator")
# the anchors' rays meet robustly (model.anchor_ray_sigma_deg 1): chosen on the validation splits of fox,
# roof, bird and the synthetic walks against least squares and 0.5-10 deg; then the rays weighed by the graph
# (model.anchor_ray_weights learned) and the start alone at prediction, chosen on this capture's validation
# split, three seeds, against the fixed weights at scales 0, 0.5 and 1 (BENCHMARKS.md, "Learned ray weights")
recall:
  translation: 0.25
  rotation_deg: 5.0
  note: "0.25 scene units and 5 deg: about one frame step of the video (median 0.27 su apart)"
validation: {every: 8}
