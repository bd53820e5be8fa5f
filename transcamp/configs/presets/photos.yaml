# photos: a collection of photos in no order, or any capture the anchors do not suit. The plain network
# (no anchors: an anchor bank's settings did not carry over from one kind of capture to another) on
# unordered windows (each frame with its most similar frames, graph.unordered).
graph:
  unordered: true
  two_view: true   # edges start at their two-view poses (chosen on fox and kitti_seq1's validation splits)
model:
  anchor: none
  anchor_geometry: false
  anchor_triangulate: 0
