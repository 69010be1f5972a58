"""The simulated multiscopic rig: procedural textured scenes with exact ground truth.

Public API (a contract for the calibration, learner and daemon stages)::

    rig = SimRig(SimConfig(views=("left", "center", "right"), seed=0))
    mv = rig.capture()            # live: renders at scene time, then advances it by 1/fps
    mv = rig.render(t=1.5, output="raw")   # any instant, ideal or raw, without advancing
    rig.ideal_cameras, rig.raw_cameras     # view → SimCamera (the TRUE raw parameters)
    img = render_board(rig.raw_cameras["left"], "checkerboard", 9, 6, 0.025, rvec, tvec)
    poses = random_board_poses(20, seed=0, cameras=rig.raw_cameras)
    obj = board_object_points("checkerboard", 9, 6, 0.025)

Modules: config (SimConfig + validation; ``realism`` turns the hard sim on), textures (dead
leaves + 1/f noise, and the kinds a local matcher fails on: low texture, textureless, gradient,
repeated), cameras (SimCamera, ideal and raw camera sets), render (planes → image: homography
warps, z-buffer, supersampling, lens distortion by one remap), scene (random drifting layouts,
thin strips), truth (exact disparity and occlusion by ray casting), photometry (per-camera
exposure, white balance, vignetting, blur, noise, after the render), board (checkerboard /
ChArUco), rig (SimRig).
A SimRig is not thread-safe: use it from one thread (e.g. the capture thread).
"""

from capture.sim.board import board_object_points, random_board_poses, render_board
from capture.sim.cameras import SimCamera
from capture.sim.config import SimConfig
from capture.sim.render import TexturedPlane, render_plane_texture, render_view
from capture.sim.rig import SimRig

__all__ = [
    "SimConfig",
    "SimRig",
    "SimCamera",
    "TexturedPlane",
    "render_board",
    "random_board_poses",
    "board_object_points",
    "render_plane_texture",
    "render_view",
]
