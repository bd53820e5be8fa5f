# bird: phone video circling a bird figurine, 184 frames at 544x960, LLFF poses_bounds.npy with the
# COLMAP model sparse/0 (the reader takes each image's intrinsics from it). Scene units. Protocol
# of ../shared/data/README.md: frames sorted by file name, every 8th is test: 161 train / 23 test.
name: bird
format: llff
root: bird
split: {every: 8}
config: fox
recall:
  translation: 0.25
  rotation_deg: 5.0
  note: "0.25 scene units and 5 deg: about one frame step of the video (median 0.20 su apart)"
validation: {every: 8}
