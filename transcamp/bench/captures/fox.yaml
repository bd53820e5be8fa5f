# fox: hand-held phone video of a fox figure on a table (instant-ngp sample), NeRF transforms.json,
# COLMAP poses in scene units. Protocol of ../shared/data/README.md: frames sorted by file name,
# every 4th frame is test (indices 3, 7, 11, ...).
name: fox
format: nerf
root: fox
split: {every: 4}
config: fox
recall:
  translation: 0.25
  rotation_deg: 5.0
  note: "0.25 scene units and 5 deg: about one frame of the hand-held video (median 0.29 su apart)"
validation: {every: 4}
