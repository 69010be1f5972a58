# Small training scenes (160×120, focal 140 px: the 640×480 rig at quarter scale, disparities
# about 0.7–11 px): stage 1 of the default weights' curriculum and the ablation's training set.
kind: sim
name: sim-train-160
sim:
  seed: 2
  relayout_every: 1
  focal_px: 140.0
rectify:
  width: 160
  height: 120
