# One camera on a linear rail (GRBL over USB serial); it stops at three positions 40 mm apart
# and takes one image at each. The scene must hold still while the camera slides.
kind: moving-eye
name: rail-camera
cameras:
  center:
    source: /dev/v4l/by-id/usb-HD_USB_Camera_HD_USB_Camera_SN0001-video-index0
    width: 1920
    height: 1080
    fps: 30
    fourcc: MJPG
    buffer_size: 2
    exposure: 156
    gain: 0
    white_balance_k: 4600
rail:
  backend: grbl                 # or tic (Pololu Tic over USB: set serial_number instead of port)
  port: /dev/serial/by-id/usb-1a86_USB_Serial-if00-port0
  baudrate: 115200
  steps_per_mm: 80
  stops_mm: [0.0, 40.0, 80.0]   # left, center, right camera positions
  speed_mm_s: 20
  accel_mm_s2: 100
  settle_s: 0.3
  soft_limits_mm: [0.0, 300.0]
  home_on_start: false
  unlock_on_start: false        # true: `$X` a controller that boots in alarm (only if you know where the carriage is)
  timeout_s: 30
calibration: null
rectify:
  width: 640
  height: 360
buffer_capacity: 64
rerun:
  sink: save
  path: /var/lib/rigd/recordings/rigd.rrd
