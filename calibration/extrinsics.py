"""Rig extrinsics: where every camera (or every rail stop) sits relative to the reference one.

World frame = the reference camera's frame (x right, y down, z forward, metres). Each pose is
world→camera, ``X_cam = R X_world + t``; the camera centre is ``C = -Rᵀ t``.

- multi-eye: each side camera is stereo-calibrated against the reference camera with both
  intrinsics held fixed (cv2.stereoCalibrate on the frames where both saw the board).
- moving-eye: one camera slides along a rail, so every stop shares the intrinsics and the
  orientation; per frame the board stays put while the camera visits every stop. Each stop's
  centre is measured in the reference stop's frame from the board poses, averaged over frames,
  and the centres are then snapped onto the least-squares line (the rail).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.board import BoardDetection, BoardSpec
from calibration.intrinsics import Intrinsics
from rig.errors import DataError
from rig.views import rig_order

#: Board views seen by both cameras of a pair needed for its stereo calibration.
MIN_PAIR_VIEWS = 3
#: Corners two views of a ChArUco board must share to count as a pair view.
MIN_SHARED_CORNERS = 6
#: A moving-eye board view in which the camera appears rotated by more than this between stops
#: means the board (or the camera mount) moved during the sweep (board-pose noise of a real
#: camera stays well below this).
MAX_STOP_ROTATION_DEG = 1.0


@dataclass
class Extrinsics:
    """Poses of all cameras in the reference camera's frame.

    rotations: view → (3, 3) world→camera. translations: view → (3,) m.
    rms_px: view → stereo (multi-eye) or board-pose (moving-eye) reprojection RMS in px.
    rail_direction: (3,) unit rail axis in the world frame (moving-eye only).
    position_spread_m: view → std over frames of the measured stop position along the rail (m,
        moving-eye only).
    """

    kind: str
    reference: str
    rotations: dict[str, np.ndarray]
    translations: dict[str, np.ndarray]
    rms_px: dict[str, float] = field(default_factory=dict)
    pair_views: dict[str, int] = field(default_factory=dict)
    rail_direction: np.ndarray | None = None
    position_spread_m: dict[str, float] = field(default_factory=dict)

    def center_m(self, view: str) -> np.ndarray:
        """(3,) centre of ``view``'s camera in the world frame (m)."""
        return -self.rotations[view].T @ self.translations[view]


def choose_reference(views) -> str:
    """The reference view: ``center`` if there is one, else the middle view of an odd rig in
    left-to-right order, else the leftmost (a plain stereo pair is referenced to its left)."""
    order = rig_order(views)
    if "center" in order:
        return "center"
    return order[len(order) // 2] if len(order) % 2 else order[0]


def correspondences(board: BoardSpec, det: BoardDetection, ids: np.ndarray | None = None):
    """(object (N, 3) float32 m, image (N, 2) float32 px) for the detection's corners, or for
    the subset ``ids`` of them."""
    obj = board.object_points()
    if ids is None:
        return obj[det.ids], det.corners
    sel = np.searchsorted(det.ids, ids)
    return obj[ids], det.corners[sel]


def _pair_points(board, dets_a, dets_b):
    frames, obj, img_a, img_b = [], [], [], []
    for frame in sorted(set(dets_a) & set(dets_b)):
        shared = np.intersect1d(dets_a[frame].ids, dets_b[frame].ids)
        if len(shared) < MIN_SHARED_CORNERS:
            continue
        o, a = correspondences(board, dets_a[frame], shared)
        _, b = correspondences(board, dets_b[frame], shared)
        frames.append(frame)
        obj.append(o.reshape(-1, 1, 3))
        img_a.append(a.reshape(-1, 1, 2))
        img_b.append(b.reshape(-1, 1, 2))
    return frames, obj, img_a, img_b


def multi_eye_extrinsics(
    board: BoardSpec,
    detections: dict[str, dict[str, BoardDetection]],
    intrinsics: dict[str, Intrinsics],
    reference: str | None = None,
) -> Extrinsics:
    """Pose of every camera relative to ``reference`` (default :func:`choose_reference`).

    detections: view → frame name → detection; the same frame name in two views is one moment.
    """
    ref = reference or choose_reference(detections)
    rotations = {ref: np.eye(3)}
    translations = {ref: np.zeros(3)}
    rms, counts = {}, {}
    for view in rig_order(detections):
        if view == ref:
            continue
        frames, obj, img_ref, img_v = _pair_points(board, detections[ref], detections[view])
        if len(frames) < MIN_PAIR_VIEWS:
            raise DataError(
                f"cameras {ref!r} and {view!r}: the board was seen by both in {len(frames)} "
                f"frame(s), need at least {MIN_PAIR_VIEWS}; capture views where the whole board "
                f"is visible to both cameras at once"
            )
        ki, kv = intrinsics[ref], intrinsics[view]
        out = cv2.stereoCalibrate(
            obj, img_ref, img_v, ki.K, ki.dist, kv.K, kv.dist, ki.image_size,
            flags=cv2.CALIB_FIX_INTRINSIC,
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12),
        )
        rms[view], R, T = float(out[0]), out[5], out[6]
        rotations[view] = np.asarray(R, np.float64)
        translations[view] = np.asarray(T, np.float64).reshape(3)
        counts[view] = len(frames)
    return Extrinsics("multi-eye", ref, rotations, translations, rms, counts)


def fit_line(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares line through (N, 3) points: (mean (3,), unit direction (3,), singular
    values (3,)). The direction is the first right singular vector of the centred points."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    mean = P.mean(axis=0)
    _, s, vt = np.linalg.svd(P - mean)
    s = np.concatenate([s, np.zeros(3 - len(s))])
    return mean, vt[0], s


def moving_eye_extrinsics(
    board: BoardSpec,
    detections: dict[str, dict[str, BoardDetection]],
    intrinsics: Intrinsics,
    reference: str | None = None,
) -> Extrinsics:
    """Rail direction and stop positions of a single camera (shared ``intrinsics``).

    detections: stop (view) name → frame name → detection; a frame name is one board placement
    seen from every stop. Raises DataError when a frame shows the camera rotating between stops.
    """
    ref = reference or choose_reference(detections)
    K, dist = intrinsics.K, intrinsics.dist
    stops = rig_order(detections)
    per_stop: dict[str, list[np.ndarray]] = {v: [] for v in stops}
    sq_err: dict[str, list[float]] = {v: [] for v in stops}
    frames = sorted(set.intersection(*(set(d) for d in detections.values())))
    used = 0
    for frame in frames:
        poses = {}
        for v in stops:
            o, i = correspondences(board, detections[v][frame])
            ok, rvec, tvec = cv2.solvePnP(o, i, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
            if not ok:
                break
            R, _ = cv2.Rodrigues(rvec)
            poses[v] = (R, tvec.reshape(3))
            proj, _ = cv2.projectPoints(o, rvec, tvec, K, dist)
            sq_err[v].extend(np.sum((proj.reshape(-1, 2) - i) ** 2, axis=1).tolist())
        if len(poses) != len(stops):
            continue
        R_ref, t_ref = poses[ref]
        for v in stops:
            R_v, t_v = poses[v]
            angle = np.degrees(np.arccos(np.clip((np.trace(R_v @ R_ref.T) - 1) / 2, -1, 1)))
            if angle > MAX_STOP_ROTATION_DEG:
                raise DataError(
                    f"frame {frame!r}: the camera at stop {v!r} looks rotated by {angle:.2f}° "
                    f"against stop {ref!r} (expected < {MAX_STOP_ROTATION_DEG}°); the board must "
                    f"not move while the camera slides, and the camera must not turn on the rail"
                )
            # Stop v's centre, in the reference stop's camera frame: board frame → ref camera.
            per_stop[v].append(R_ref @ (-R_v.T @ t_v) + t_ref)
        used += 1
    if used < MIN_PAIR_VIEWS:
        raise DataError(
            f"moving-eye: the board was found at every stop in {used} frame(s), need at least "
            f"{MIN_PAIR_VIEWS}; keep the board fully visible from all stops during each sweep"
        )
    measured = {v: np.mean(per_stop[v], axis=0) for v in stops}
    _, direction, _ = fit_line(np.stack([measured[v] for v in stops]))
    if direction @ (measured[stops[-1]] - measured[stops[0]]) < 0:
        direction = -direction  # point from the first stop to the last (left → right)
    # Repeatability of each stop's position along the rail over the board placements (what the
    # baselines depend on; the depth component of a single board pose is far noisier).
    spread = {v: float(np.std(np.asarray(per_stop[v]) @ direction)) for v in stops}
    rotations, translations = {}, {}
    for v in stops:
        # The rail model: same orientation everywhere, centres exactly on a line through the
        # reference stop; off-line scatter is measurement noise.
        s = float(direction @ (measured[v] - measured[ref]))
        rotations[v] = np.eye(3)
        translations[v] = -(s * direction)
    rms = {v: float(np.sqrt(np.mean(sq_err[v]))) for v in stops}
    return Extrinsics("moving-eye", ref, rotations, translations, rms,
                      {v: used for v in stops}, direction, spread)


def _compose(r_j, t_j, r_v, t_v):
    """Board→reference (r_j, t_j) then reference→camera (r_v, t_v): board→camera (rvec, tvec)."""
    R_j, _ = cv2.Rodrigues(r_j)
    R_v, _ = cv2.Rodrigues(r_v)
    r, _ = cv2.Rodrigues(R_v @ R_j)
    return r.reshape(3), R_v @ t_j + t_v


def _compose_jacobian(r_j, t_j, r_v, t_v, eps=1e-7):
    """(6, 12) d(rvec, tvec of the composition)/d(r_j, t_j, r_v, t_v), central differences
    (the composition is smooth and cheap; the projection's own Jacobian is OpenCV's)."""
    x0 = np.concatenate([r_j, t_j, r_v, t_v])
    J = np.empty((6, 12))
    for i in range(12):
        xp, xm = x0.copy(), x0.copy()
        xp[i] += eps
        xm[i] -= eps
        fp = np.concatenate(_compose(xp[0:3], xp[3:6], xp[6:9], xp[9:12]))
        fm = np.concatenate(_compose(xm[0:3], xm[3:6], xm[6:9], xm[9:12]))
        J[:, i] = (fp - fm) / (2 * eps)
    return J


def refine_jointly(
    board: BoardSpec,
    detections: dict[str, dict[str, BoardDetection]],
    intrinsics: dict[str, Intrinsics],
    extrinsics: Extrinsics,
    iterations: int = 30,
    fix_k3: bool = False,
) -> tuple[dict[str, Intrinsics], Extrinsics, float]:
    """Bundle adjustment of a multi-eye rig: every camera's K and distortion, every side
    camera's pose, and every board pose (in the reference frame), against all corners at once.

    Pairwise stereo calibration with fixed intrinsics leaves each camera's focal-length error in
    its own pose (as a depth offset of ~ Z·Δf/f, i.e. an apparent off-line centre); sharing the
    board poses between all cameras ties their scales together. Levenberg–Marquardt on the normal
    equations (a few hundred parameters), OpenCV's projection Jacobian chained through the pose
    composition. Returns (intrinsics, extrinsics, overall RMS px).
    """
    views = rig_order(detections)
    ref = extrinsics.reference
    sides = [v for v in views if v != ref]
    obj_all = board.object_points().astype(np.float64)
    # Board poses in the reference frame: from the reference's own view, else via a side camera.
    frames = sorted({f for v in views for f in detections[v]})
    poses = {}
    for f in frames:
        for v in [ref] + sides:
            det = detections[v].get(f)
            if det is None:
                continue
            ok, rvec, tvec = cv2.solvePnP(obj_all[det.ids], det.corners.astype(np.float64),
                                          intrinsics[v].K, intrinsics[v].dist)
            if not ok:
                continue
            R_c, _ = cv2.Rodrigues(rvec)
            R_v, t_v = extrinsics.rotations[v], extrinsics.translations[v]
            r, _ = cv2.Rodrigues(R_v.T @ R_c)
            poses[f] = (r.reshape(3), R_v.T @ (tvec.reshape(3) - t_v))
            break
    frames = [f for f in frames if f in poses]
    obs = [(v, f) for v in views for f in frames if f in detections[v]]

    n_int = 9
    cam_off = {v: i * n_int for i, v in enumerate(views)}
    ext_off = {v: len(views) * n_int + i * 6 for i, v in enumerate(sides)}
    frm_off = {f: len(views) * n_int + len(sides) * 6 + i * 6 for i, f in enumerate(frames)}
    x = np.zeros(len(views) * n_int + len(sides) * 6 + len(frames) * 6)
    for v in views:
        K, d = intrinsics[v].K, intrinsics[v].dist
        x[cam_off[v]:cam_off[v] + 9] = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d[:5]]
    for v in sides:
        r, _ = cv2.Rodrigues(extrinsics.rotations[v])
        x[ext_off[v]:ext_off[v] + 6] = [*r.reshape(3), *extrinsics.translations[v]]
    for f in frames:
        x[frm_off[f]:frm_off[f] + 6] = [*poses[f][0], *poses[f][1]]
    fixed = [cam_off[v] + 8 for v in views] if fix_k3 else []

    def unpack(x, v, f):
        fx, fy, cx, cy = x[cam_off[v]:cam_off[v] + 4]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        dist = x[cam_off[v] + 4:cam_off[v] + 9]
        r_j, t_j = x[frm_off[f]:frm_off[f] + 3], x[frm_off[f] + 3:frm_off[f] + 6]
        if v == ref:
            r_v, t_v = np.zeros(3), np.zeros(3)
        else:
            r_v, t_v = x[ext_off[v]:ext_off[v] + 3], x[ext_off[v] + 3:ext_off[v] + 6]
        return K, dist, r_j, t_j, r_v, t_v

    def evaluate(x, jac: bool):
        res, rows = [], []
        for v, f in obs:
            det = detections[v][f]
            K, dist, r_j, t_j, r_v, t_v = unpack(x, v, f)
            rvec, tvec = _compose(r_j, t_j, r_v, t_v)
            proj, J = cv2.projectPoints(obj_all[det.ids], rvec, tvec, K, dist)
            res.append((proj.reshape(-1, 2) - det.corners).ravel())
            if jac:
                rows.append((v, f, J, r_j, t_j, r_v, t_v))
        r = np.concatenate(res)
        if not jac:
            return r, None
        Jfull = np.zeros((len(r), len(x)))
        row = 0
        for v, f, J, r_j, t_j, r_v, t_v in rows:
            n = J.shape[0]
            # OpenCV's column order: rvec(3) tvec(3) f(2) c(2) dist(k)
            Jpose = J[:, :6] @ _compose_jacobian(r_j, t_j, r_v, t_v)
            Jfull[row:row + n, frm_off[f]:frm_off[f] + 6] = Jpose[:, :6]
            if v != ref:
                Jfull[row:row + n, ext_off[v]:ext_off[v] + 6] = Jpose[:, 6:]
            c = cam_off[v]
            Jfull[row:row + n, c:c + 4] = J[:, 6:10]
            Jfull[row:row + n, c + 4:c + 9] = J[:, 10:15]
            row += n
        if fixed:
            Jfull[:, fixed] = 0.0
        return r, Jfull

    lam = 1e-3
    r, J = evaluate(x, True)
    cost = float(r @ r)
    for _ in range(iterations):
        A = J.T @ J
        g = J.T @ r
        diag = np.diag(A).copy()
        diag[diag == 0] = 1.0
        step = np.linalg.solve(A + lam * np.diag(diag), -g)
        x_new = x + step
        r_new, _ = evaluate(x_new, False)
        cost_new = float(r_new @ r_new)
        if cost_new < cost:
            converged = (cost - cost_new) < 1e-10 * cost
            x, cost, lam = x_new, cost_new, lam * 0.3
            if converged:
                break
            r, J = evaluate(x, True)
        else:
            lam *= 10
            if lam > 1e8:
                break
    rms = float(np.sqrt(cost / (len(r) / 2)))
    new_intr = {}
    for v in views:
        K, dist, *_ = unpack(x, v, frames[0])
        old = intrinsics[v]
        new_intr[v] = Intrinsics(K=K, dist=dist.copy(), image_size=old.image_size, rms_px=old.rms_px,
                                 frames=old.frames, per_view_rms=old.per_view_rms,
                                 dropped=old.dropped)
    rotations, translations = {ref: np.eye(3)}, {ref: np.zeros(3)}
    for v in sides:
        R, _ = cv2.Rodrigues(x[ext_off[v]:ext_off[v] + 3])
        rotations[v], translations[v] = R, x[ext_off[v] + 3:ext_off[v] + 6].copy()
    # Per-camera RMS under the joint model.
    r_final, _ = evaluate(x, False)
    per_cam, i = {}, 0
    for v, f in obs:
        n = 2 * len(detections[v][f])
        per_cam.setdefault(v, []).append(r_final[i:i + n])
        i += n
    rms_v = {v: float(np.sqrt(np.mean(np.concatenate(per_cam[v]) ** 2) * 2)) for v in per_cam}
    for v in views:
        new_intr[v].rms_px = rms_v.get(v, new_intr[v].rms_px)
    ext = Extrinsics("multi-eye", ref, rotations, translations,
                     {v: rms_v[v] for v in sides if v in rms_v}, extrinsics.pair_views)
    return new_intr, ext, rms
