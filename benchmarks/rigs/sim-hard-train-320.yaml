# Hard training scenes at 320×240 (focal 280 px: the 640×480 rig at half scale, disparities
# about 1.5–22 px), everything on (sim.realism 1), seed 12: the hard sim's curriculum stage.
kind: sim
name: sim-hard-train-320
sim:
  seed: 12
  relayout_every: 1
  focal_px: 280.0
  realism: 1.0
rectify:
  width: 320
  height: 240
