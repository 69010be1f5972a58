# Held-out sim test set of docs/RESULTS.md: same rig, a seed never used in training (9001),
# a fresh random layout at every capture.
kind: sim
name: sim-test
sim:
  seed: 9001
  relayout_every: 1
rectify:
  width: 640
  height: 480
