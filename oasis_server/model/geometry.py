"""SO(3) / SE(3) in torch: differentiable, dtype- and device-preserving, batched over leading dimensions.

The torch twin of ``oasis_client.se3`` (same names, same conventions, agreeing to float64 precision): poses are
4x4 ``[[R, p], [0, 1]]`` child-to-parent transforms, ``pose6 = [x, y, z, rx, ry, rz]`` (axis-angle), quaternions
``[x, y, z, w]``, actions per the paper's Eq. 2 in frame ``"ee"`` (``rho(T_{h-1}^-1 T_h)``) or ``"base"``
(``[p_h - p_{h-1}, log(R_h R_{h-1}^T)]``). Training uses it to build camera-frame targets; the policy to turn
predictions into poses.

Every branch is computed for every element and selected with ``torch.where``, with the unused branch fed safe
values, so gradients stay finite (also at the identity) and the functions trace without data-dependent shapes.
"""

from __future__ import annotations

from typing import Literal

import torch

Frame = Literal["ee", "base"]

_SMALL_ANGLE_SQ = 1e-8  # below: Taylor series for the Rodrigues coefficients
_NEAR_PI_COS = -0.7  # below: axis from the symmetric part, sin(theta) too small to divide by


def _check(x: torch.Tensor, trailing: tuple[int, ...], name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.ndim < len(trailing) or tuple(x.shape[x.ndim - len(trailing) :]) != trailing:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, trailing))}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got {x.dtype}")
    return x


def _check_frame(frame: str) -> None:
    if frame not in ("ee", "base"):
        raise ValueError(f"frame must be 'ee' or 'base', got {frame!r}")


def _eye3(like: torch.Tensor) -> torch.Tensor:
    return torch.eye(3, dtype=like.dtype, device=like.device)


def _transpose(m: torch.Tensor) -> torch.Tensor:
    return m.transpose(-1, -2)


def _homogeneous(rot: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) and (..., 3) -> (..., 4, 4), broadcasting the leading dims."""
    lead = torch.broadcast_shapes(rot.shape[:-2], pos.shape[:-1])
    top = torch.cat([rot.expand(*lead, 3, 3), pos.expand(*lead, 3).unsqueeze(-1)], dim=-1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=rot.dtype, device=rot.device).expand(*lead, 1, 4)
    return torch.cat([top, bottom], dim=-2)


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix: ``skew(a) @ b == cross(a, b)``."""
    v = _check(v, (3,), "skew")
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [
            torch.stack([zero, -z, y], dim=-1),
            torch.stack([z, zero, -x], dim=-1),
            torch.stack([-y, x, zero], dim=-1),
        ],
        dim=-2,
    )


def vee(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3): inverse of :func:`skew` applied to the skew part of ``m``."""
    m = _check(m, (3, 3), "vee")
    return 0.5 * torch.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], dim=-1
    )


def so3_exp(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrix (Rodrigues; exact and differentiable at zero)."""
    rotvec = _check(rotvec, (3,), "so3_exp")
    theta_sq = (rotvec * rotvec).sum(-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    # (1 - cos t) / t^2 written as 2 sin^2(t/2) / t^2 to avoid cancellation at small t.
    a = torch.where(small, 1.0 - theta_sq / 6.0 + theta_sq**2 / 120.0, torch.sin(theta) / theta)
    half_sin = torch.sin(0.5 * theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0 + theta_sq**2 / 720.0, 2.0 * half_sin * half_sin / (theta * theta))
    k = skew(rotvec)
    return _eye3(rotvec) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrix -> (..., 3) axis-angle with angle in [0, pi].

    Exact near the identity and correct up to pi, where the axis comes from the symmetric part
    ``(R + R^T)/2 = cos(t) I + (1 - cos(t)) a a^T``; its sign follows the skew part, and at exactly pi the
    axis's largest-magnitude component is positive (as in ``oasis_client.se3``).
    """
    rot = _check(rot, (3, 3), "so3_log")
    ones = torch.ones(rot.shape[:-2], dtype=rot.dtype, device=rot.device)
    cos = ((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) * 0.5).clamp(-1.0, 1.0)
    w = vee(rot)  # sin(theta) * axis
    sin_sq = (w * w).sum(-1)
    small = (sin_sq < _SMALL_ANGLE_SQ) & (cos > 0.0)
    near_pi = cos < _NEAR_PI_COS
    generic = ~small & ~near_pi

    sin_generic = torch.sqrt(torch.where(generic, sin_sq, ones))
    # theta / sin(theta) = asin(s)/s as a series in s^2 near zero.
    scale = torch.where(
        small,
        1.0 + sin_sq / 6.0 + 3.0 * sin_sq**2 / 40.0,
        torch.atan2(sin_generic, cos) / sin_generic,
    )
    regular = scale[..., None] * w

    sym = 0.5 * (rot + _transpose(rot))
    denom = torch.where(near_pi, 1.0 - cos, ones)
    outer = (sym - cos[..., None, None] * _eye3(rot)) / denom[..., None, None]  # a a^T
    column = outer.diagonal(dim1=-2, dim2=-1).argmax(-1)
    index = column[..., None, None].expand(*column.shape, 3, 1)
    axis = torch.gather(outer, -1, index).squeeze(-1)  # a_k * a, with a_k^2 the largest
    axis_sq = torch.where(near_pi, (axis * axis).sum(-1), ones)
    axis = axis * torch.rsqrt(axis_sq)[..., None]
    sign_tol = 10 * torch.finfo(rot.dtype).eps
    flip = (axis * w).sum(-1) < -sign_tol
    axis = torch.where(flip[..., None], -axis, axis)
    # tiny keeps sqrt's gradient finite at exactly pi; it moves theta by at most sqrt(tiny).
    theta_pi = torch.atan2(torch.sqrt(sin_sq + torch.finfo(rot.dtype).tiny), cos)
    return torch.where(near_pi[..., None], theta_pi[..., None] * axis, regular)


def rotation_angle(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (...) rotation angle in [0, pi]."""
    rotvec = so3_log(rot)
    return torch.linalg.vector_norm(rotvec, dim=-1)


def so3_slerp(rot_a: torch.Tensor, rot_b: torch.Tensor, alpha: float | torch.Tensor) -> torch.Tensor:
    """Geodesic interpolation ``R_a exp(alpha log(R_a^T R_b))``; alpha broadcasts over leading dims."""
    rot_a = _check(rot_a, (3, 3), "so3_slerp rot_a")
    rot_b = _check(rot_b, (3, 3), "so3_slerp rot_b")
    alpha = torch.as_tensor(alpha, dtype=rot_a.dtype, device=rot_a.device)
    delta = so3_log(_transpose(rot_a) @ rot_b)
    return rot_a @ so3_exp(alpha[..., None] * delta)


def matrix_from_quat(quat: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternion [x, y, z, w] (normalised here) -> (..., 3, 3) rotation matrix."""
    quat = _check(quat, (4,), "matrix_from_quat")
    x, y, z, w = (quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)).unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], dim=-1),
            torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], dim=-1),
            torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], dim=-1),
        ],
        dim=-2,
    )


def quat_from_matrix(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrix -> (..., 4) unit quaternion [x, y, z, w] with w >= 0."""
    rotvec = so3_log(rot)
    theta_sq = (rotvec * rotvec).sum(-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    scale = torch.where(small, 0.5 - theta_sq / 48.0, torch.sin(0.5 * theta) / theta)
    w = torch.where(small, 1.0 - theta_sq / 8.0, torch.cos(0.5 * theta))
    return torch.cat([scale[..., None] * rotvec, w[..., None]], dim=-1)


def pose_to_matrix(pose6: torch.Tensor) -> torch.Tensor:
    """(..., 6) [x, y, z, rx, ry, rz] -> (..., 4, 4) homogeneous pose."""
    pose6 = _check(pose6, (6,), "pose_to_matrix")
    return _homogeneous(so3_exp(pose6[..., 3:]), pose6[..., :3])


def matrix_to_pose(T: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) homogeneous pose -> (..., 6) [x, y, z, rx, ry, rz]."""
    T = _check(T, (4, 4), "matrix_to_pose")
    return torch.cat([T[..., :3, 3], so3_log(T[..., :3, :3])], dim=-1)


def compose(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """``A @ B`` for (..., 4, 4) poses (broadcasting): ``a_from_c = compose(a_from_b, b_from_c)``."""
    return _check(A, (4, 4), "compose A") @ _check(B, (4, 4), "compose B")


def inverse(T: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) -> (..., 4, 4) rigid inverse ``[[R^T, -R^T p], [0, 1]]``."""
    T = _check(T, (4, 4), "inverse")
    rot_t = _transpose(T[..., :3, :3])
    return _homogeneous(rot_t, -(rot_t @ T[..., :3, 3:4]).squeeze(-1))


def relative_actions(T_seq: torch.Tensor, frame: Frame = "ee") -> torch.Tensor:
    """(..., H+1, 4, 4) pose sequence (``T_0`` = current) -> (..., H, 6) relative actions (paper Eq. 2)."""
    _check_frame(frame)
    T_seq = _check(T_seq, (4, 4), "relative_actions")
    if T_seq.ndim < 3 or T_seq.shape[-3] < 2:
        raise ValueError(
            f"relative_actions: need a sequence of at least 2 poses (..., H+1, 4, 4), got {tuple(T_seq.shape)}"
        )
    prev, nxt = T_seq[..., :-1, :, :], T_seq[..., 1:, :, :]
    if frame == "ee":
        return matrix_to_pose(inverse(prev) @ nxt)
    return torch.cat(
        [nxt[..., :3, 3] - prev[..., :3, 3], so3_log(nxt[..., :3, :3] @ _transpose(prev[..., :3, :3]))],
        dim=-1,
    )


def apply_actions(T0: torch.Tensor, actions6: torch.Tensor, frame: Frame = "ee") -> torch.Tensor:
    """(..., 4, 4) start pose and (..., H, 6) actions -> (..., H, 4, 4) cumulative poses ``T_1 .. T_H``.

    The exact inverse of :func:`relative_actions` in the same frame.
    """
    _check_frame(frame)
    T0 = _check(T0, (4, 4), "apply_actions T0")
    actions6 = _check(actions6, (6,), "apply_actions actions6")
    if actions6.ndim < 2:
        raise ValueError(f"apply_actions: actions6 must be (..., H, 6), got {tuple(actions6.shape)}")
    steps = pose_to_matrix(actions6)
    current = T0
    poses = []
    for h in range(actions6.shape[-2]):
        step = steps[..., h, :, :]
        if frame == "ee":
            current = current @ step
        else:
            current = _homogeneous(step[..., :3, :3] @ current[..., :3, :3], current[..., :3, 3] + step[..., :3, 3])
        poses.append(current)
    return torch.stack(poses, dim=-3)


def interpolate(T_a: torch.Tensor, T_b: torch.Tensor, alpha: float | torch.Tensor) -> torch.Tensor:
    """Pose between ``T_a`` (alpha 0) and ``T_b`` (alpha 1): lerp of positions, slerp of rotations."""
    T_a = _check(T_a, (4, 4), "interpolate T_a")
    T_b = _check(T_b, (4, 4), "interpolate T_b")
    alpha = torch.as_tensor(alpha, dtype=T_a.dtype, device=T_a.device)
    rot = so3_slerp(T_a[..., :3, :3], T_b[..., :3, :3], alpha)
    pos = (1.0 - alpha[..., None]) * T_a[..., :3, 3] + alpha[..., None] * T_b[..., :3, 3]
    return _homogeneous(rot, pos)


def world_to_camera(T_world: torch.Tensor, base_from_camera: torch.Tensor) -> torch.Tensor:
    """Base/world-frame poses (..., 4, 4) -> camera frame: ``inverse(base_from_camera) @ T``."""
    return inverse(base_from_camera) @ _check(T_world, (4, 4), "world_to_camera T_world")


def camera_to_world(T_camera: torch.Tensor, base_from_camera: torch.Tensor) -> torch.Tensor:
    """Camera-frame poses (..., 4, 4) -> base/world frame: ``base_from_camera @ T``."""
    return _check(base_from_camera, (4, 4), "camera_to_world base_from_camera") @ _check(
        T_camera, (4, 4), "camera_to_world T_camera"
    )
