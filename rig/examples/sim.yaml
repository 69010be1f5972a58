# The built-in simulated rig: three ideal cameras 4 cm apart, procedural scenes with exact
# ground truth. `rigd finetune --live` and `rigd capture` use this when no --rig is given.
kind: sim
name: sim-triplet
sim:
  views: [left, center, right]
  baseline_m: 0.04
  focal_px: 560.0
  fps: 10.0
  output: ideal      # ideal = already rectified; raw = per-camera intrinsics, distortion, pose error
  # seed: 0         # unset: a fresh seed per run (logged, and in each scene's meta.json); set it to repeat a run
rectify:
  width: 640
  height: 480
buffer_capacity: 64
finetune:            # the learner's own configs: online.trainer.TrainConfig, LossConfig, LoopConfig
  train: {preset: small, crop: [256, 512], batch: 2, lr: 1.0e-4}
  loss: {mode: full, w_photo: 1.0, w_unc: 0.01, w_mutual: 0.03, w_smooth: 0.03}
  # torch_threads unset: 1 beside the live rig, one per core for --data (the source stops)
  loop: {checkpoint_dir: checkpoints, checkpoint_every: 50}
  # live view (online.liveview.LiveViewConfig): infer (and draw the disparity) at 320×240; at
  # scale 4 (160×120) the default weights are off by ~56 px on the area-downscaled sim (its
  # texture is 4× finer per pixel than anything they were trained on), at 2 by 2.8, at 1 by 1.2
  # guided: true hints the live net with each set's multiscopic proxy, as `rigd infer` does
  # (EPE 6.2 → 0.59 px here, grab → display +0.1 s on a CPU that also trains; README, Depth);
  # min_width: 640 runs the shown pair upsampled to the weights' training width (for a camera
  # much smaller than 640 px; it costs the larger forward, so not here); lr_check: 2 gives the
  # unguided frames the net's own left–right check, as `rigd infer --no-guide` (Bad-2 4.9 →
  # 4.1 % here, twice the network time per frame)
  live: {scale: 2}
rerun:
  sink: save
  path: rigd.rrd
