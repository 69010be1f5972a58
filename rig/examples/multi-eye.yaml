# Three identical USB cameras (Sony IMX322, 1920x1080 MJPG) on one line, 4 cm apart.
# Use /dev/v4l/by-id paths so that left and right never swap after a reboot or re-plug
# (`rigd devices` lists them). Exposure, gain and white balance are locked to equal manual
# values: the photometric loss needs the views to look alike.
kind: multi-eye
name: imx322-triplet
cameras:
  left:
    source: /dev/v4l/by-id/usb-HD_USB_Camera_HD_USB_Camera_SN0001-video-index0
    width: 1920
    height: 1080
    fps: 30
    fourcc: MJPG
    buffer_size: 2
    exposure: 156
    gain: 0
    white_balance_k: 4600
  center:
    source: /dev/v4l/by-id/usb-HD_USB_Camera_HD_USB_Camera_SN0002-video-index0
    width: 1920
    height: 1080
    fps: 30
    fourcc: MJPG
    buffer_size: 2
    exposure: 156
    gain: 0
    white_balance_k: 4600
  right:
    source: /dev/v4l/by-id/usb-HD_USB_Camera_HD_USB_Camera_SN0003-video-index0
    width: 1920
    height: 1080
    fps: 30
    fourcc: MJPG
    buffer_size: 2
    exposure: 156
    gain: 0
    white_balance_k: 4600
baseline_m: 0.04
max_skew_s: 0.016      # half a frame period at 30 fps
calibration: null      # set to the file written by `rigd calibrate`, e.g. calib.yaml
rectify:
  width: 640
  height: 360
  crop_margin: 0.02
buffer_capacity: 64
buffer_take_hz: 5     # the buffer takes the newest set 5 times a second (the trainer needs far fewer);
                      # the other sets of the 30 fps cameras are grabbed but never decoded
finetune:
  train: {preset: small, crop: [256, 512], batch: 2, lr: 1.0e-4}
  loop: {checkpoint_dir: /var/lib/rigd/checkpoints, checkpoint_every: 100}
rerun:
  sink: connect
  url: rerun+http://127.0.0.1:9876/proxy
