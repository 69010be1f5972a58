# Small training scenes (320×240, focal 280 px: the 640×480 rig at half scale, disparities
# about 1.5–22 px): stage 2 of the default weights' curriculum.
kind: sim
name: sim-train-320
sim:
  seed: 3
  relayout_every: 1
  focal_px: 280.0
rectify:
  width: 320
  height: 240
