# kitti_seq1: 51 consecutive frames of a KITTI odometry drive (left grey camera), GPS/INS poses in
# metres. Protocol of ../shared/data/README.md: every 5th frame is test (indices 4, 9, 14, ...).
name: kitti_seq1
format: kitti
root: kitti_seq1
split: {every: 5}
config: kitti
recall:
  translation: 1.0
  rotation_deg: 2.0
  note: "1 m and 2 deg: closer than the neighbouring frame (1.2 m apart)"
validation: {every: 5}
