# photos: a collection of photos in no order, or any capture the anchors do not suit. The plain network
# (no anchors: an anchor bank's settings did not carry over from one kind of capture to another) on
# unordered windows (each frame with its most similar frames, graph.unordered).
graph:
  unordered: true
model:
  anchor: none
  anchor_geometry: false
  anchor_triangulate: 0
