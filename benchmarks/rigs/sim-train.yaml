# Training scenes for the default weights (online/weights/small.pt): the built-in sim rig with a
# fresh random layout at every capture, seed 1. Never used for evaluation.
kind: sim
name: sim-train
sim:
  seed: 1
  relayout_every: 1
rectify:
  width: 640
  height: 480
