"""The simulated multiscopic rig: procedural textured scenes with exact ground truth, ideal
(rectified) and raw (own intrinsics, distortion, pose error) cameras, calibration boards."""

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
