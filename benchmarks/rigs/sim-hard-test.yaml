# Held-out hard sim test set: sim-hard-train's rig (sim.realism 1) with a seed never used in
# training (4243), a fresh random layout at every capture.
kind: sim
name: sim-hard-test
sim:
  seed: 4243
  relayout_every: 1
  realism: 1.0
rectify:
  width: 640
  height: 480
