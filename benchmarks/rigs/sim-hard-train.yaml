# Hard training scenes (issue 11, item 4): the built-in sim rig with everything StereoSGBM gets
# wrong turned on (sim.realism 1): low-texture, textureless, gradient and repeated-pattern
# surfaces, thin poles and wires, and per-camera exposure/gain, white balance, vignetting, blur
# and sensor noise. Ground truth stays exact. A fresh layout at every capture, seed 11.
kind: sim
name: sim-hard-train
sim:
  seed: 11
  relayout_every: 1
  realism: 1.0
rectify:
  width: 640
  height: 480
