"""The simulated multiscopic rig: a live, drifting procedural scene seen by ideal or raw cameras.

Live behaviour of ``capture()``: it renders the scene at the current scene time, then advances the
time by ``1/fps``; surfaces drift (bounded oscillation, see scene.py). Every
``cfg.relayout_every`` captures (0 = never) it first draws a fresh layout (``new_scene()``) and
restarts the scene time at 0, so a long live run sees many scenes, not one. The next layout is
built ahead in small steps (one step of ~0.05–0.1 s per capture, from the capture after a
switch on), so a live source does not stall for a whole layout (~0.5 s); whatever is left at
the switch is finished then. The result is the same layout that ``new_scene()`` would draw.

Photometry (capture.sim.photometry): each camera's image, ideal or raw, goes through that
camera's exposure/gain, white balance, vignetting, blur and noise after the ideal render; ground
truth is computed from the geometry alone, so it is the same with or without them.

Determinism: raw camera errors come from ``SeedSequence([seed, 1])``, the k-th layout from
``SeedSequence([seed, 2, k])``, the cameras' photometric differences from
``SeedSequence([seed, 3])`` and the sensor noise of a render from ``SeedSequence([seed, 4,
scene index, output, time in µs])``; nothing depends on wall-clock time except the timestamps.
"""

from __future__ import annotations

import time

import numpy as np

from capture.multiview import Multiview
from capture.sim.cameras import SimCamera, make_ideal_cameras, make_raw_cameras
from capture.sim.config import OUTPUTS, VIEW_OFFSETS, SimConfig, validate
from capture.sim.photometry import CameraPhotometry, apply_photometry, draw_photometry, gain_map
from capture.sim.render import render_plane_texture, render_view
from capture.sim.scene import SceneLayout, layout_builder
from capture.sim.textures import run_steps
from capture.sim.things import things_builder
from capture.sim.truth import center_depth, disparity_from_invdepth, occlusion_mask
from rig.errors import ConfigError


class _Done:
    """A finished layout_builder: iterating it returns the layout at once."""

    def __init__(self, layout: SceneLayout):
        self.layout = layout

    def __iter__(self):
        return self

    def __next__(self):
        raise StopIteration(self.layout)


class SimRig:
    """Simulated rig (see module docstring).

    ideal_cameras: view → SimCamera, shared K, R = I, centres (±b, 0, 0) / (0, ±b, 0), no
        distortion. raw_cameras: view → the TRUE raw SimCamera (own K, distortion, pose error).
    photometry: view → CameraPhotometry, the camera's fixed photometric differences.
    """

    def __init__(self, cfg: SimConfig | None = None):
        self.cfg = cfg if cfg is not None else SimConfig()
        if not isinstance(self.cfg, SimConfig):
            raise ConfigError(f"SimRig: expected a SimConfig, got {type(self.cfg).__name__}")
        validate(self.cfg)  # again: fields may have been changed since construction
        self.ideal_cameras: dict[str, SimCamera] = make_ideal_cameras(self.cfg)
        raw_rng = np.random.default_rng(np.random.SeedSequence([self.cfg.seed, 1]))
        self.raw_cameras: dict[str, SimCamera] = make_raw_cameras(self.cfg, raw_rng)
        photo_rng = np.random.default_rng(np.random.SeedSequence([self.cfg.seed, 3]))
        self.photometry: dict[str, CameraPhotometry] = draw_photometry(self.cfg, photo_rng)
        self._gain_maps: dict[tuple[str, str], np.ndarray] = {}
        self.scene_index = -1
        self.scene_time_s = 0.0
        self.captures = 0
        self.layout: SceneLayout
        self._pending = None  # layout_builder of layout scene_index + 1, partly built
        self.new_scene()

    # -- scene control -------------------------------------------------------------------------

    def new_scene(self) -> None:
        """Draw the next random layout (deterministic from seed and a counter); time → 0."""
        self.scene_index += 1
        builder = self._pending if self._pending is not None else self._builder(self.scene_index)
        self._pending = None
        self.layout = run_steps(builder)
        self.scene_time_s = 0.0

    def _builder(self, index: int):
        rng = np.random.default_rng(np.random.SeedSequence([self.cfg.seed, 2, index]))
        build = things_builder if self.cfg.style == "things" else layout_builder
        return build(self.cfg, rng)

    def _advance_pending(self) -> None:
        """Take one step of building the next layout (live mode with relayout_every > 0)."""
        if not self.cfg.relayout_every:
            return
        if self._pending is None:
            self._pending = self._builder(self.scene_index + 1)
        if self._pending is not None:
            try:
                next(self._pending)
            except StopIteration as done:
                # finished early: keep the result for new_scene()
                layout = done.value
                self._pending = iter(_Done(layout))

    def capture(self) -> Multiview:
        """Next live scene in ``cfg.output`` form; advances time by 1/fps (see module doc)."""
        every = self.cfg.relayout_every
        if every and self.captures and self.captures % every == 0:
            self.new_scene()
        else:
            self._advance_pending()
        mv = self.render()
        mv.seq = self.captures
        self.captures += 1
        self.scene_time_s += 1.0 / self.cfg.fps
        return mv

    # -- rendering -----------------------------------------------------------------------------

    def render(self, t: float | None = None, output: str | None = None,
               occlusion: bool = True) -> Multiview:
        """The current layout at scene time ``t`` (default: now), without advancing time.

        output: "ideal" (rectified, with gt_disparity and occlusion) or "raw"; default cfg.output.
        occlusion: compute the ideal output's occlusion masks (False: none, ``{}``; they cost
        one ray cast per plane and side view, most of a things scene's render).
        """
        t = self.scene_time_s if t is None else float(t)
        output = self.cfg.output if output is None else output
        if output not in OUTPUTS:
            raise ConfigError(f"sim render output: expected one of {list(OUTPUTS)}, got {output!r}")
        planes = self.layout.planes_at(t)
        cams = self.ideal_cameras if output == "ideal" else self.raw_cameras
        ss = self.cfg.supersample
        images = {v: render_view(cam, planes, ss, backdrop=True) for v, cam in cams.items()}
        images = self._photometric(images, cams, output, t)
        stamp = time.monotonic_ns()
        b = self.cfg.baseline_m
        positions = {}
        for v in self.cfg.views:
            ox, oy = VIEW_OFFSETS[v]
            positions[v] = float((ox + oy) * b)
        extra = {"scene_time_s": t, "seed": self.cfg.seed, "scene_index": self.scene_index}
        mv_kwargs = dict(
            images=images,
            timestamps_ns={v: stamp for v in images},
            positions_m=positions,
            rig_kind="sim",
            camera_ids={v: f"sim-{v}" for v in images},
            extra=extra,
        )
        if output == "raw":
            extra["raw"] = True
            return Multiview(rectified=False, focal_px=None, **mv_kwargs)
        center = self.ideal_cameras["center"]
        invd, ids = center_depth(center, planes)
        occlusion = {
            v: occlusion_mask(center, cam, planes, invd, ids, backdrop=True)
            for v, cam in self.ideal_cameras.items() if v != "center"
        } if occlusion else {}
        extra["raw"] = False
        return Multiview(
            rectified=True, focal_px=self.cfg.focal_px,
            gt_disparity=disparity_from_invdepth(invd, self.cfg.focal_px, b),
            occlusion=occlusion, **mv_kwargs,
        )

    def _photometric(self, images: dict[str, np.ndarray], cams: dict[str, SimCamera],
                     output: str, t: float) -> dict[str, np.ndarray]:
        """Each view's image through its camera's photometry (module docstring)."""
        if all(p.is_identity for p in self.photometry.values()):
            return images
        t_us = int(round(abs(t) * 1e6)) * 2 + (t < 0)
        rng = np.random.default_rng(np.random.SeedSequence(
            [self.cfg.seed, 4, max(self.scene_index, 0), OUTPUTS.index(output), t_us]))
        out = {}
        for v, img in images.items():
            p = self.photometry[v]
            key = (output, v)
            if key not in self._gain_maps:
                self._gain_maps[key] = gain_map(cams[v], p)
            out[v] = apply_photometry(img, p, self._gain_maps[key], rng)
        return out

    def render_plane_texture(self, camera: SimCamera, texture: np.ndarray, rvec, tvec, size_m,
                             background: np.ndarray | tuple | None = None) -> np.ndarray:
        """Render one textured rectangle (pose: plane frame → world) through ``camera``.

        See capture.sim.render.render_plane_texture; uses this rig's supersampling.
        """
        return render_plane_texture(camera, texture, rvec, tvec, size_m, background,
                                    self.cfg.supersample)
