"""SO(3) / SE(3) in numpy: float64, batched over leading dimensions.

Conventions used everywhere in OASIS serve:

- A pose is a 4x4 homogeneous matrix ``T = [[R, p], [0, 1]]`` mapping points of the child frame into the
  parent frame (``base_from_ee``, ``base_from_camera``). ``compose(A, B) = A @ B``.
- ``pose6 = [x, y, z, rx, ry, rz]``: position plus axis-angle rotation vector (angle = norm, in [0, pi]).
- Quaternions are ``[x, y, z, w]`` (scalar last) with ``w >= 0``.
- Actions follow the paper's Eq. 2: frame ``"ee"`` is ``a_h = rho(T_{h-1}^-1 T_h)`` (motion expressed in the
  previous end-effector frame); frame ``"base"`` is ``[p_h - p_{h-1}, log(R_h R_{h-1}^T)]`` (motion expressed in
  the base frame, rotation applied on the left).

The server has no other: training's targets (``oasis_server.train.dataset``) and the policy's absolute targets
(``oasis_server.policy``) are computed with it too.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Frame = Literal["ee", "base"]

# Below this squared angle the Rodrigues coefficients switch to their Taylor series (0/0 otherwise).
_SMALL_ANGLE_SQ = 1e-8
# Below this cosine the log recovers the axis from the symmetric part: sin(theta) is too small to divide by.
_NEAR_PI_COS = -0.7
# At exactly pi the sign of the axis is arbitrary; below this |w . axis| the canonical sign is kept.
_SIGN_TOL = 10 * np.finfo(np.float64).eps


def _as_array(x: np.ndarray, trailing: tuple[int, ...], name: str) -> np.ndarray:
    """float64 view of ``x`` after checking its trailing shape."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < len(trailing) or a.shape[a.ndim - len(trailing) :] != trailing:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, trailing))}), got {a.shape}")
    return a


def _check_frame(frame: str) -> None:
    if frame not in ("ee", "base"):
        raise ValueError(f"frame must be 'ee' or 'base', got {frame!r}")


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrix: ``skew(a) @ b == cross(a, b)``."""
    v = _as_array(v, (3,), "skew")
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack(
        [
            np.stack([zero, -z, y], axis=-1),
            np.stack([z, zero, -x], axis=-1),
            np.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def vee(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3): inverse of :func:`skew` applied to the skew part of ``m``."""
    m = _as_array(m, (3, 3), "vee")
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], axis=-1
    )


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrix (Rodrigues; exact near zero)."""
    rotvec = _as_array(rotvec, (3,), "so3_exp")
    theta_sq = np.sum(rotvec * rotvec, axis=-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    theta = np.sqrt(np.where(small, 1.0, theta_sq))
    # (1 - cos t) / t^2 written as 2 sin^2(t/2) / t^2 to avoid cancellation at small t.
    a = np.where(small, 1.0 - theta_sq / 6.0 + theta_sq**2 / 120.0, np.sin(theta) / theta)
    half_sin = np.sin(0.5 * theta)
    b = np.where(small, 0.5 - theta_sq / 24.0 + theta_sq**2 / 720.0, 2.0 * half_sin * half_sin / (theta * theta))
    k = skew(rotvec)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrix -> (..., 3) axis-angle with angle in [0, pi].

    Exact near the identity (series in sin^2) and correct up to pi, where the axis comes from the symmetric part
    ``(R + R^T)/2 = cos(t) I + (1 - cos(t)) a a^T``. Its sign follows the skew part; at exactly pi (no skew
    part) the axis's largest-magnitude component is made positive.
    """
    rot = _as_array(rot, (3, 3), "so3_log")
    cos = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    w = vee(rot)  # sin(theta) * axis
    sin_sq = np.sum(w * w, axis=-1)
    small = (sin_sq < _SMALL_ANGLE_SQ) & (cos > 0.0)
    near_pi = cos < _NEAR_PI_COS
    generic = ~small & ~near_pi

    sin_generic = np.sqrt(np.where(generic, sin_sq, 1.0))
    # theta / sin(theta) = asin(s)/s as a series in s^2 near zero.
    scale = np.where(
        small,
        1.0 + sin_sq / 6.0 + 3.0 * sin_sq**2 / 40.0,
        np.arctan2(sin_generic, cos) / sin_generic,
    )
    out = scale[..., None] * w

    if np.any(near_pi):
        out[near_pi] = _log_near_pi(rot[near_pi], cos[near_pi], w[near_pi])
    return out


def _log_near_pi(rot: np.ndarray, cos: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations with cos(theta) < -0.7 -> (N, 3) axis-angle."""
    sym = 0.5 * (rot + np.swapaxes(rot, -1, -2))
    outer = (sym - cos[:, None, None] * np.eye(3)) / (1.0 - cos)[:, None, None]  # a a^T
    column = np.argmax(np.diagonal(outer, axis1=-2, axis2=-1), axis=-1)
    axis = np.take_along_axis(outer, column[:, None, None], axis=-1)[..., 0]  # a_k * a, with a_k^2 the largest
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    flip = np.sum(axis * w, axis=-1) < -_SIGN_TOL
    axis = np.where(flip[:, None], -axis, axis)
    theta = np.arctan2(np.sqrt(np.sum(w * w, axis=-1)), cos)
    return theta[:, None] * axis


FOLD_ROUNDING = 1e-5  # radians past pi still taken for pi (float32 rounding of a half-turn)


def fold_rotvec(rotvec: np.ndarray, margin: float = 0.5) -> np.ndarray:
    """(..., 3) axis-angle -> the same rotations, continuous across the pi boundary (for learned models).

    :func:`so3_log` flips the sign of the vector as a rotation passes through pi, and a gripper pointing down
    sits exactly there. Within ``margin`` of pi, vectors whose x component is negative are replaced by the
    equivalent vector (angle - 2 pi) * axis, so nearby rotations get nearby vectors (angles up to pi + margin).
    The seam moves to rotations about axes perpendicular to x, far from the usual tool orientations.
    """
    rotvec = _as_array(rotvec, (3,), "fold_rotvec")
    theta = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    # pi stored as float32 reads back as 3.1415927 > np.pi: such vectors are still the half-turn itself.
    fold = (theta > np.pi - margin) & (theta <= np.pi + FOLD_ROUNDING) & (rotvec[..., :1] < 0.0)
    folded = rotvec * (1.0 - 2.0 * np.pi / np.where(fold, theta, 1.0))
    return np.where(fold, folded, rotvec).astype(np.result_type(rotvec, np.float32), copy=False)


def mean_rotation(rot: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (3, 3): the rotation nearest their elementwise mean (chordal L2 mean, by SVD)."""
    rot = _as_array(rot, (3, 3), "mean_rotation")
    u, _, vt = np.linalg.svd(rot.reshape(-1, 3, 3).mean(axis=0))
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def unwrap_rotvec(rotvec: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> the same rotations, each as whichever of ``theta a`` and ``(theta - 2 pi) a`` lies
    nearer ``center`` (3,) (angles then run up to 2 pi).

    With ``center`` the log of a set's mean rotation, rotations on either side of a half-turn keep nearby
    vectors where :func:`so3_log` flips their sign: the seam goes to the rotation opposite the set's middle.
    """
    rotvec = _as_array(rotvec, (3,), "unwrap_rotvec")
    theta = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    other = rotvec * (1.0 - 2.0 * np.pi / np.maximum(theta, _SMALL_ANGLE_SQ))
    nearer = np.linalg.norm(other - center, axis=-1) < np.linalg.norm(rotvec - center, axis=-1)
    return np.where(nearer[..., None] & (theta > 0.0), other, rotvec)


def rotation_angle(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...) rotation angle in [0, pi]."""
    return np.linalg.norm(so3_log(rot), axis=-1)


def so3_slerp(rot_a: np.ndarray, rot_b: np.ndarray, alpha: float | np.ndarray) -> np.ndarray:
    """Geodesic interpolation ``R_a exp(alpha log(R_a^T R_b))``; alpha broadcasts over leading dims."""
    rot_a = _as_array(rot_a, (3, 3), "so3_slerp rot_a")
    rot_b = _as_array(rot_b, (3, 3), "so3_slerp rot_b")
    alpha = np.asarray(alpha, dtype=np.float64)
    delta = so3_log(np.swapaxes(rot_a, -1, -2) @ rot_b)
    return rot_a @ so3_exp(alpha[..., None] * delta)


def matrix_from_quat(quat: np.ndarray) -> np.ndarray:
    """(..., 4) quaternion [x, y, z, w] (normalised here) -> (..., 3, 3) rotation matrix."""
    quat = _as_array(quat, (4,), "matrix_from_quat")
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if np.any(norm == 0.0):
        raise ValueError("matrix_from_quat: zero quaternion")
    x, y, z, w = np.moveaxis(quat / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrix -> (..., 4) unit quaternion [x, y, z, w] with w >= 0."""
    rotvec = so3_log(rot)
    theta_sq = np.sum(rotvec * rotvec, axis=-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    theta = np.sqrt(np.where(small, 1.0, theta_sq))
    # sin(t/2)/t as a series near zero.
    scale = np.where(small, 0.5 - theta_sq / 48.0, np.sin(0.5 * theta) / theta)
    w = np.where(small, 1.0 - theta_sq / 8.0, np.cos(0.5 * theta))
    return np.concatenate([scale[..., None] * rotvec, w[..., None]], axis=-1)


def pose_to_matrix(pose6: np.ndarray) -> np.ndarray:
    """(..., 6) [x, y, z, rx, ry, rz] -> (..., 4, 4) homogeneous pose."""
    pose6 = _as_array(pose6, (6,), "pose_to_matrix")
    out = np.zeros(pose6.shape[:-1] + (4, 4))
    out[..., :3, :3] = so3_exp(pose6[..., 3:])
    out[..., :3, 3] = pose6[..., :3]
    out[..., 3, 3] = 1.0
    return out


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) homogeneous pose -> (..., 6) [x, y, z, rx, ry, rz]."""
    T = _as_array(T, (4, 4), "matrix_to_pose")
    return np.concatenate([T[..., :3, 3], so3_log(T[..., :3, :3])], axis=-1)


def compose(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` for (..., 4, 4) poses (broadcasting): ``a_from_c = compose(a_from_b, b_from_c)``."""
    return _as_array(A, (4, 4), "compose A") @ _as_array(B, (4, 4), "compose B")


def inverse(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 4, 4) rigid inverse ``[[R^T, -R^T p], [0, 1]]`` (exact, no general matrix inverse)."""
    T = _as_array(T, (4, 4), "inverse")
    rot_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def relative_actions(T_seq: np.ndarray, frame: Frame = "ee") -> np.ndarray:
    """(..., H+1, 4, 4) pose sequence (``T_0`` = current) -> (..., H, 6) relative actions (paper Eq. 2).

    ``"ee"``: ``a_h = rho(T_{h-1}^-1 T_h)``; ``"base"``: ``[p_h - p_{h-1}, log(R_h R_{h-1}^T)]``.
    """
    _check_frame(frame)
    T_seq = _as_array(T_seq, (4, 4), "relative_actions")
    if T_seq.ndim < 3 or T_seq.shape[-3] < 2:
        raise ValueError(f"relative_actions: need a sequence of at least 2 poses (..., H+1, 4, 4), got {T_seq.shape}")
    prev, nxt = T_seq[..., :-1, :, :], T_seq[..., 1:, :, :]
    if frame == "ee":
        return matrix_to_pose(inverse(prev) @ nxt)
    rot_prev_t = np.swapaxes(prev[..., :3, :3], -1, -2)
    return np.concatenate(
        [nxt[..., :3, 3] - prev[..., :3, 3], so3_log(nxt[..., :3, :3] @ rot_prev_t)],
        axis=-1,
    )


def apply_actions(T0: np.ndarray, actions6: np.ndarray, frame: Frame = "ee") -> np.ndarray:
    """(..., 4, 4) start pose and (..., H, 6) actions -> (..., H, 4, 4) cumulative poses ``T_1 .. T_H``.

    The exact inverse of :func:`relative_actions` in the same frame.
    """
    _check_frame(frame)
    T0 = _as_array(T0, (4, 4), "apply_actions T0")
    actions6 = _as_array(actions6, (6,), "apply_actions actions6")
    if actions6.ndim < 2:
        raise ValueError(f"apply_actions: actions6 must be (..., H, 6), got {actions6.shape}")
    steps = pose_to_matrix(actions6)  # (..., H, 4, 4)
    current = T0
    poses = []
    for h in range(actions6.shape[-2]):
        step = steps[..., h, :, :]
        if frame == "ee":
            current = current @ step
        else:
            nxt = np.zeros(np.broadcast_shapes(current.shape, step.shape))
            nxt[..., :3, :3] = step[..., :3, :3] @ current[..., :3, :3]
            nxt[..., :3, 3] = current[..., :3, 3] + step[..., :3, 3]
            nxt[..., 3, 3] = 1.0
            current = nxt
        poses.append(current)
    return np.stack(poses, axis=-3)


def interpolate(T_a: np.ndarray, T_b: np.ndarray, alpha: float | np.ndarray) -> np.ndarray:
    """Pose between ``T_a`` (alpha 0) and ``T_b`` (alpha 1): lerp of positions, slerp of rotations."""
    T_a = _as_array(T_a, (4, 4), "interpolate T_a")
    T_b = _as_array(T_b, (4, 4), "interpolate T_b")
    alpha = np.asarray(alpha, dtype=np.float64)
    rot = so3_slerp(T_a[..., :3, :3], T_b[..., :3, :3], alpha)
    pos = (1.0 - alpha[..., None]) * T_a[..., :3, 3] + alpha[..., None] * T_b[..., :3, 3]
    out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = pos
    out[..., 3, 3] = 1.0
    return out


def world_to_camera(T_world: np.ndarray, base_from_camera: np.ndarray) -> np.ndarray:
    """Base/world-frame poses (..., 4, 4) -> the same poses in the camera frame: ``inverse(base_from_camera) @ T``."""
    return inverse(base_from_camera) @ _as_array(T_world, (4, 4), "world_to_camera T_world")


def camera_to_world(T_camera: np.ndarray, base_from_camera: np.ndarray) -> np.ndarray:
    """Camera-frame poses (..., 4, 4) -> base/world frame: ``base_from_camera @ T`` (inverse of world_to_camera)."""
    return _as_array(base_from_camera, (4, 4), "camera_to_world base_from_camera") @ _as_array(
        T_camera, (4, 4), "camera_to_world T_camera"
    )
