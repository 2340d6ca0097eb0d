"""A small numpy renderer for the mock tabletop: pinhole cameras, painter's algorithm, filled convex polygons.

The table is ray-cast per pixel (a checkerboard, so motion is visible); every object is a handful of convex
polygons, shaded by a fixed light, culled when facing away, clipped at the near plane, sorted far to near by
object, and filled with vectorised half-plane tests inside each polygon's bounding box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oasis_client.sim.scene import (
    BLOCK_COLORS,
    BLOCK_SIZE,
    BOWL_FLOOR,
    BOWL_HEIGHT,
    BOWL_RADIUS_BOTTOM,
    BOWL_RADIUS_TOP,
    TABLE_MAX,
    TABLE_MIN,
    Scene,
    block_pose,
)

NEAR = 0.01  # metres in front of the camera
CHECKER = 0.05  # table square size
TABLE_COLORS = np.array([[196, 164, 120], [178, 146, 104]], np.uint8)
FLOOR_COLOR = np.array([105, 105, 112], np.uint8)
WALL_COLOR = np.array([200, 205, 212], np.uint8)
BOWL_WALL = (232, 232, 226)
BOWL_INSIDE = (192, 192, 186)
BOWL_BOTTOM = (168, 168, 162)
GRIPPER_COLOR = (70, 72, 78)
SHADOW_COLOR = (95, 78, 60)
LIGHT = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
CIRCLE_SEGMENTS = 24

# A unit cube's faces as corner indices (counter-clockwise seen from outside) and outward normals.
_CUBE_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
_CUBE_FACES = (
    ((0, 1, 3, 2), (-1, 0, 0)),
    ((4, 6, 7, 5), (1, 0, 0)),
    ((0, 4, 5, 1), (0, -1, 0)),
    ((2, 3, 7, 6), (0, 1, 0)),
    ((0, 2, 6, 4), (0, 0, -1)),
    ((1, 5, 7, 3), (0, 0, 1)),
)
_CIRCLE = np.stack(
    [
        np.cos(np.linspace(0, 2 * math.pi, CIRCLE_SEGMENTS, endpoint=False)),
        np.sin(np.linspace(0, 2 * math.pi, CIRCLE_SEGMENTS, endpoint=False)),
    ],
    axis=-1,
)


@dataclass(frozen=True)
class Face:
    """A convex planar polygon in the base frame; ``normal`` (outward) enables culling and shading."""

    points: np.ndarray  # (n, 3)
    color: tuple[int, int, int]
    normal: np.ndarray | None = None


def box_faces(pose: np.ndarray, size: tuple[float, float, float], color: tuple[int, int, int]) -> list[Face]:
    """The six faces of a box of ``size`` centred at ``pose`` (4x4 base_from_box)."""
    corners = (_CUBE_CORNERS * np.asarray(size)) @ pose[:3, :3].T + pose[:3, 3]
    normals = np.array([n for _, n in _CUBE_FACES], float) @ pose[:3, :3].T
    return [Face(corners[list(idx)], color, normals[k]) for k, (idx, _) in enumerate(_CUBE_FACES)]


def circle(center: np.ndarray, radius: float, z: float) -> np.ndarray:
    """(CIRCLE_SEGMENTS, 3) points of a horizontal circle."""
    points = np.empty((CIRCLE_SEGMENTS, 3))
    points[:, :2] = center[:2] + radius * _CIRCLE
    points[:, 2] = z
    return points


def _half_planes(points: np.ndarray) -> np.ndarray | None:
    """(n, 3) rows (a, b, c), a*x + b*y + c >= 0 inside the convex polygon ``points`` (either winding); None if flat."""
    nxt = np.concatenate([points[1:], points[:1]])
    ex, ey = nxt[:, 0] - points[:, 0], nxt[:, 1] - points[:, 1]
    area = float(np.sum(points[:, 0] * nxt[:, 1] - nxt[:, 0] * points[:, 1]))
    if abs(area) < 1e-9:
        return None
    sign = 1.0 if area > 0 else -1.0
    return sign * np.stack([-ey, ex, ey * points[:, 0] - ex * points[:, 1]], axis=-1)


def fill_convex(image: np.ndarray, points: np.ndarray, color: np.ndarray, within: np.ndarray | None = None) -> None:
    """Fill the convex polygon ``points`` ((n, 2) pixels, either winding), cut to the convex ``within`` if given.

    Scanline form: each row's span is the intersection of the edges' half-planes, computed for all rows at once,
    so the per-pixel work is two comparisons whatever the polygon's vertex count.
    """
    height, width = image.shape[:2]
    low, high = points.min(axis=0), points.max(axis=0)
    x0, y0 = max(int(math.floor(low[0])), 0), max(int(math.floor(low[1])), 0)
    x1, y1 = min(int(math.ceil(high[0])), width), min(int(math.ceil(high[1])), height)
    if x0 >= x1 or y0 >= y1:
        return
    planes = _half_planes(points)
    if planes is None:
        return
    if within is not None:
        clip = _half_planes(within)
        if clip is None:
            return
        planes = np.concatenate([planes, clip])
    ys = np.arange(y0, y1) + 0.5
    a = planes[:, 0:1]
    rest = planes[:, 1:2] * ys + planes[:, 2:3]  # (edges, rows): a*x + rest >= 0
    steep = np.abs(a) > 1e-12
    bound = -rest / np.where(steep, a, 1.0)
    left = np.where(steep & (a > 0), bound, -np.inf).max(axis=0)
    right = np.where(steep & (a < 0), bound, np.inf).min(axis=0)
    # Horizontal edges exclude whole rows.
    left = np.where(np.all(steep | (rest >= 0), axis=0), left, np.inf)
    xs = np.arange(x0, x1) + 0.5
    inside = (xs >= left[:, None]) & (xs <= right[:, None])
    image[y0:y1, x0:x1][inside] = color


def clip_near(points: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Sutherland-Hodgman: the part of a camera-frame polygon ((n, 3)) with z >= near."""
    if np.all(points[:, 2] >= near):
        return points
    out = []
    for a, b in zip(points, np.roll(points, -1, axis=0)):
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            out.append(a + (b - a) * ((near - a[2]) / (b[2] - a[2])))
    return np.array(out).reshape(-1, 3)


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Andrew's monotone chain over (n, 2) points."""
    ordered = points[np.lexsort((points[:, 1], points[:, 0]))]

    def turns_left(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]) > 0

    def half(seq: np.ndarray) -> list[np.ndarray]:
        chain: list[np.ndarray] = []
        for p in seq:
            while len(chain) >= 2 and not turns_left(chain[-2], chain[-1], p):
                chain.pop()
            chain.append(p)
        return chain

    lower, upper = half(ordered), half(ordered[::-1])
    return np.array(lower[:-1] + upper[:-1])


class Camera:
    """A pinhole camera (OpenCV axes): projection, the ray-cast table background (cached per pose), face drawing."""

    def __init__(self, intrinsics: np.ndarray, width: int, height: int) -> None:
        self.intrinsics = np.asarray(intrinsics, dtype=np.float64)
        if self.intrinsics.shape != (3, 3):
            raise ValueError(f"camera intrinsics must be 3x3, got {self.intrinsics.shape}")
        self.width, self.height = width, height
        u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        pixels = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
        self._rays = pixels @ np.linalg.inv(self.intrinsics).T  # camera-frame directions, z = 1
        self._background_key: bytes | None = None
        self._background: np.ndarray | None = None

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """(n, 3) camera-frame points (z > 0) -> (n, 2) pixel coordinates."""
        uvw = points_camera @ self.intrinsics.T
        return uvw[:, :2] / uvw[:, 2:3]

    def background(self, base_from_camera: np.ndarray) -> np.ndarray:
        """The table, floor and wall, ray-cast per pixel (cached while the camera does not move)."""
        key = base_from_camera.tobytes()
        if key != self._background_key or self._background is None:
            rays = self._rays @ base_from_camera[:3, :3].T
            origin = base_from_camera[:3, 3]
            image = np.empty((self.height * self.width, 3), np.uint8)
            image[:] = WALL_COLOR
            down = rays[:, 2] < -1e-9
            s = np.where(down, -origin[2] / np.where(down, rays[:, 2], -1.0), -1.0)
            hits = down & (s > 0)
            xy = origin[:2] + s[:, None] * rays[:, :2]
            on_table = hits & np.all((xy >= TABLE_MIN) & (xy <= TABLE_MAX), axis=1)
            image[hits & ~on_table] = FLOOR_COLOR
            squares = np.floor(xy[on_table] / CHECKER).astype(np.int64)
            image[on_table] = TABLE_COLORS[(squares[:, 0] + squares[:, 1]) & 1]
            self._background = image.reshape(self.height, self.width, 3)
            self._background_key = key
        return self._background.copy()

    def draw_face(self, image: np.ndarray, face: Face, rotation_t: np.ndarray, origin: np.ndarray) -> None:
        """Shade, cull, clip and fill one base-frame face (camera pose given as R^T and origin)."""
        color = np.asarray(face.color, np.float64)
        if face.normal is not None:
            if face.normal @ (face.points[0] - origin) >= 0.0:
                return  # facing away
            color = color * (0.55 + 0.45 * max(0.0, float(face.normal @ LIGHT)))
        points = clip_near((face.points - origin) @ rotation_t.T)
        if len(points) >= 3:
            fill_convex(image, self.project(points), np.clip(color, 0, 255).astype(np.uint8))


def bowl_faces(camera: Camera, base_from_camera: np.ndarray, center: np.ndarray) -> list[_PixelFace]:
    """The bowl as seen from this camera: silhouette (wall), opening (inside) and the visible part of the floor.

    Painted as flat polygons in pixel space: the silhouette is the hull of the rim and the foot, and the floor is
    cut to the opening, so the near wall hides it correctly.
    """
    rim = circle(center, BOWL_RADIUS_TOP, BOWL_HEIGHT)
    foot = circle(center, BOWL_RADIUS_BOTTOM, 0.0)
    floor = circle(center, BOWL_RADIUS_BOTTOM * 0.9, BOWL_FLOOR)
    rotation_t = base_from_camera[:3, :3].T
    origin = base_from_camera[:3, 3]
    in_camera = (np.concatenate([rim, foot, floor]) - origin) @ rotation_t.T
    if np.any(in_camera[:, 2] < NEAR):
        return []  # the camera is inside or beside the bowl: skip it rather than draw it wrongly
    pixels = camera.project(in_camera)
    n = CIRCLE_SEGMENTS
    rim_px, foot_px, floor_px = pixels[:n], pixels[n : 2 * n], pixels[2 * n :]
    silhouette = convex_hull(np.concatenate([rim_px, foot_px]))
    return [
        _PixelFace(silhouette, BOWL_WALL),
        _PixelFace(rim_px, BOWL_INSIDE),
        _PixelFace(floor_px, BOWL_BOTTOM, within=rim_px),
    ]


@dataclass(frozen=True)
class _PixelFace:
    """A polygon already in pixel coordinates (the bowl's outlines)."""

    pixels: np.ndarray
    color: tuple[int, int, int]
    within: np.ndarray | None = None  # clip polygon


def render_view(
    camera: Camera,
    base_from_camera: np.ndarray,
    scene: Scene,
    ee_pose: np.ndarray,
    finger_gap: float,
) -> np.ndarray:
    """One HxWx3 uint8 image of the scene and the gripper from ``base_from_camera``."""
    image = camera.background(base_from_camera)
    rotation_t = base_from_camera[:3, :3].T
    origin = base_from_camera[:3, 3]

    def depth(point: np.ndarray) -> float:
        return float(rotation_t[2] @ (point - origin))

    layers: list[tuple[float, list[Face] | list[_PixelFace]]] = []
    tool = ee_pose[:3, 3]
    if tool[2] > 0.0:
        shadow = circle(tool, 0.022, 0.0005)
        layers.append((depth(shadow[0]) + 1.0, [Face(shadow, SHADOW_COLOR)]))  # on the table: under everything
    bowl_center = np.array([scene.bowl_center[0], scene.bowl_center[1], BOWL_HEIGHT / 2])
    bowl_depth = depth(bowl_center)
    layers.append((bowl_depth, bowl_faces(camera, base_from_camera, scene.bowl_center)))
    for i, block in enumerate(scene.blocks):
        faces = box_faces(block_pose(block), (BLOCK_SIZE,) * 3, BLOCK_COLORS[block.color])
        # Blocks in the bowl are painted right after it, whatever their depth: the bowl cannot hide them.
        key = bowl_depth - 1e-6 * (1 + block.position[2]) if scene.in_bowl(i) else depth(block.position)
        layers.append((key, faces))
    for part_pose, size in gripper_parts(ee_pose, finger_gap):
        layers.append((depth(part_pose[:3, 3]), box_faces(part_pose, size, GRIPPER_COLOR)))
    layers.sort(key=lambda item: -item[0])
    for _, faces in layers:
        for face in faces:
            if isinstance(face, _PixelFace):
                fill_convex(image, face.pixels, np.asarray(face.color, np.uint8), face.within)
            else:
                camera.draw_face(image, face, rotation_t, origin)
    return image


def gripper_parts(ee_pose: np.ndarray, finger_gap: float) -> list[tuple[np.ndarray, tuple[float, float, float]]]:
    """Two fingers (reaching down to the tool point, ``finger_gap`` apart along EE y), the palm and the wrist."""
    parts = []
    for side in (-1.0, 1.0):
        parts.append((_offset(ee_pose, [0.0, side * (finger_gap / 2 + 0.006), -0.025]), (0.018, 0.012, 0.05)))
    parts.append((_offset(ee_pose, [0.0, 0.0, -0.058]), (0.025, finger_gap + 0.03, 0.016)))
    parts.append((_offset(ee_pose, [0.0, 0.0, -0.1]), (0.04, 0.04, 0.068)))
    return parts


def _offset(pose: np.ndarray, translation: list[float]) -> np.ndarray:
    shifted = pose.copy()
    shifted[:3, 3] = pose[:3, 3] + pose[:3, :3] @ np.asarray(translation)
    return shifted
