# kitti_seq1: 51 consecutive frames of a KITTI odometry drive (left grey camera), GPS/INS poses in
# metres. Protocol of the benchmark (BENCHMARKS.md): every 5th frame is test (indices 4, 9, 14, ...).
name: kitti_seq1
format: kitti
root: kitti_seq1
split: {every: 5}
config: kitti
# the drive preset (transcamp/configs/presets/drive.yaml), no override of its own:
preset: drive
# anchors for the rotation only (model.anchor_translation regressed: the centre is regressed as the plain
# network regresses it, the anchor's centre one of its inputs; along a straight road the anchors' rays are
# nearly parallel, so their meeting point is ill posed), each start turned by its two-view rotation and
# averaged over the 5 most similar training frames, and the learned rotation correction switched off at
# prediction (model.correction_scale 0). Chosen on this capture's validation split, two seeds, against the
# plain network, anchored centres with and without triangulation, triangulation as an input, half-resolution
# SIFT, and scales 0.25-1 (scripts/choose_correction.py; BENCHMARKS.md, "kitti_seq1: the rotation from the anchors")
recall:
  translation: 1.0
  rotation_deg: 2.0
  note: "1 m and 2 deg: closer than the neighbouring frame (1.2 m apart)"
validation: {every: 5}
