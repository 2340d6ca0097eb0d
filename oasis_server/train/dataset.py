"""LeRobot v3.0 dataset reader that builds OASIS training samples.

Reads ``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/*/*.parquet`` and the data parquet files; image
features come from PNG/JPEG structs in parquet, video features from MP4 files (decoded with OpenCV). Everything is
decoded once at load and resized to the model's image size, so ``__getitem__`` is an array lookup. The state and
action vectors are read by their value names (:func:`pose_columns`), never by their shape alone.

Each sample at frame t of an episode carries (H = chunk size, indices past the episode's end clamp to its last
frame, so the arm holds still there):

- ``actions`` (H, 7): ``a_h = relative motion from pose t+h-1 to pose t+h`` (se3.relative_actions, in the
  checkpoint's action frame) + the gripper command of tick t+h-1;
- ``trajectory`` (H, 6): poses t+1 .. t+H in the trajectory camera's frame (world_to_camera through the extrinsic)
  as [position, axis-angle] (the paper's camera-frame SE(3) targets), each rotation vector taken on the side of
  the half-turn nearer the data's mean rotation, so targets do not flip sign between nearby poses.

The extrinsic is the trajectory camera's calibration (info.json's ``camera.extrinsic``, or the one passed), except
in an episode that records where that camera really was (``cameras/<name>/extrinsic`` in meta/episodes, a 4x4
base_from_camera: demonstrations recorded from cameras moved off their calibration): its labels are in that frame.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from oasis_client import se3
from oasis_server.checkpoint.normalization import model_state

IMAGE_PREFIX = "observation.images."
PoseSource = Literal["state", "action"]


MIN_RANGE = 1e-3  # narrowest q01..q99 span a dimension is normalised over (metres / radians / gripper units)


def _quantile_bounds(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension (q01, q99), each span at least MIN_RANGE."""
    low = np.quantile(values, 0.01, axis=0)
    high = np.quantile(values, 0.99, axis=0)
    narrow = high - low < MIN_RANGE
    middle = 0.5 * (low + high)
    return np.where(narrow, middle - MIN_RANGE / 2, low), np.where(narrow, middle + MIN_RANGE / 2, high)


class DatasetError(ValueError):
    """The directory is not a LeRobot v3 dataset this reader can train from; the message says why."""


POSE_LAYOUT = ("x", "y", "z", "rx", "ry", "rz", "gripper")  # what the model's state and actions are made of
# The names LeRobot datasets give the parts of that pose, once a prefix naming the end effector (ee., eef_, tcp_)
# and a ".pos" suffix are dropped: LeRobot's own end-effector processors write ee.x .. ee.wz (a rotation vector)
# and ee.gripper_pos; robomimic-style converters eef_pos_0 .. and eef_axis_angle_0 ...
_POSE_ALIASES = {
    "x": ("x", "pos_x", "position_x", "pos_0", "position_0"),
    "y": ("y", "pos_y", "position_y", "pos_1", "position_1"),
    "z": ("z", "pos_z", "position_z", "pos_2", "position_2"),
    "rx": ("rx", "wx", "rotvec_x", "axis_angle_x", "rotvec_0", "axis_angle_0"),
    "ry": ("ry", "wy", "rotvec_y", "axis_angle_y", "rotvec_1", "axis_angle_1"),
    "rz": ("rz", "wz", "rotvec_z", "axis_angle_z", "rotvec_2", "axis_angle_2"),
    "gripper": ("gripper", "gripper_pos", "gripper_position", "gripper_state", "gripper_cmd", "gripper_command"),
}
_POSE_ROLE = {alias: role for role, aliases in _POSE_ALIASES.items() for alias in aliases}
_EE_PREFIX = re.compile(r"^(robot0_eef|end_effector|eef|ee|tcp)[._]")


def _pose_role(name: str) -> str | None:
    """Which part of [x, y, z, rx, ry, rz, gripper] a feature's value name is, if any."""
    plain = _EE_PREFIX.sub("", re.sub(r"[\s-]+", "_", name.strip().lower())).removesuffix(".pos")
    return _POSE_ROLE.get(plain)


def pose_columns(feature: dict[str, Any], key: str, where: str) -> list[int]:
    """The columns of ``feature`` that hold x, y, z, rx, ry, rz, gripper, in that order, found by their names.

    A dataset whose vector holds something else (joint positions, a quaternion, Euler angles, deltas) is refused:
    read by shape alone it would train without a word, on numbers that mean something else.
    """
    names = feature.get("names")
    if isinstance(names, dict):  # LeRobot v2-style {"motors": [...]}
        names = [name for group in names.values() for name in (group if isinstance(group, list) else [group])]
    width = int(np.prod(feature.get("shape") or [0]))
    expected = (
        f"expected an end-effector pose named {list(POSE_LAYOUT)} (metres, an axis-angle rotation, the "
        "gripper 0 open .. 1 closed; ee.x .. ee.wz, eef_pos_0 .., eef_axis_angle_0 .. read as those)"
    )
    if not isinstance(names, list) or len(names) != width or not all(isinstance(n, str) for n in names):
        raise DatasetError(f"{where}: {key} names {names!r} do not name its {width} values: {expected}")
    columns: dict[str, int] = {}
    for i, name in enumerate(names):
        role = _pose_role(name)
        if role is not None:
            columns.setdefault(role, i)  # a second "gripper" (the other finger) is the same command
    missing = [role for role in POSE_LAYOUT if role not in columns]
    if missing:
        raise DatasetError(
            f"{where}: {key} names {names}: {expected}; {missing} not found (joint positions, "
            "quaternions and Euler angles are not read)"
        )
    return [columns[role] for role in POSE_LAYOUT]


@dataclass(frozen=True)
class CameraInfo:
    """One image or video feature of the dataset and its calibration."""

    name: str  # the feature key without "observation.images."
    key: str
    kind: str  # "image" | "video"
    height: int
    width: int
    intrinsics: np.ndarray | None  # 3x3 K at (height, width)
    extrinsic: np.ndarray | None  # 4x4 base_from_camera


def _pyarrow_parquet() -> Any:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise ImportError("reading a LeRobot dataset needs pyarrow: pip install pyarrow") from None
    return pq


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path} is missing: not a LeRobot dataset") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path} is not valid JSON: {e}") from None


def load_extrinsic(path: str | Path) -> np.ndarray:
    """A 4x4 base_from_camera from a JSON file: a bare 4x4 list of rows, or ``{"extrinsic": 4x4}``."""
    data = _load_json(Path(path))
    if isinstance(data, dict):
        data = data.get("extrinsic", data.get("base_from_camera"))
    try:
        matrix = np.asarray(data, dtype=np.float64)
    except (TypeError, ValueError):
        matrix = np.zeros(0)  # not numbers: refused below
    if matrix.shape != (4, 4) or not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise DatasetError(f"{path}: the extrinsic must be a 4x4 homogeneous matrix (base_from_camera)")
    rot = matrix[:3, :3]
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
        raise DatasetError(f"{path}: the extrinsic's rotation block is not a rotation matrix")
    return matrix


def _decode_image(cell: Any, key: str) -> np.ndarray:
    """A parquet image cell ({bytes, path} struct, or raw bytes) -> HxWx3 uint8 RGB."""
    import cv2

    data = cell.get("bytes") if isinstance(cell, dict) else cell
    if data is None:
        raise DatasetError(f"{key}: an image cell has no embedded bytes (external image paths are not supported)")
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{key}: an image cell could not be decoded")
    return np.ascontiguousarray(image[..., ::-1])


class DemonstrationDataset:
    """OASIS training samples from a LeRobot v3.0 dataset directory.

    ``cameras`` picks and orders the image features by name (default: all, in info.json order);
    ``trajectory_camera`` is the camera whose frame the trajectory is expressed in (default: the first);
    ``extrinsic`` (base_from_camera) overrides the dataset's calibration of that camera, and is required when the
    dataset records none. ``resize`` maps each decoded HxWx3 frame to what training wants (the Policy's resize,
    so training sees exactly what inference will). ``pose_source`` says which poses define the motion: the
    measured ``state`` (default) or the commanded absolute ``action`` (for datasets whose action column is one).
    ``episodes`` restricts the samples to those episode indices; ``successful_only`` to the episodes whose ``success``
    is true, where meta/episodes has that column (a recorded rollout, labelled by the operator); ``load_images=False``
    reads only the numbers (targets and normalisation statistics without decoding a frame).
    """

    def __init__(
        self,
        root: str | Path,
        *,
        cameras: Sequence[str] | None = None,
        trajectory_camera: str | None = None,
        extrinsic: np.ndarray | None = None,
        action_frame: se3.Frame = "ee",
        chunk_size: int = 8,
        resize: Callable[[np.ndarray], np.ndarray] | None = None,
        state_key: str = "observation.state",
        action_key: str = "action",
        pose_source: PoseSource = "state",
        episodes: Sequence[int] | None = None,
        successful_only: bool = False,
        load_images: bool = True,
    ) -> None:
        if action_frame not in ("ee", "base"):
            raise ValueError(f"action_frame must be 'ee' or 'base', got {action_frame!r}")
        if pose_source not in ("state", "action"):
            raise ValueError(f"pose_source must be 'state' or 'action', got {pose_source!r}")
        self.root = Path(root)
        self.info = _load_json(self.root / "meta" / "info.json")
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise DatasetError(
                f"{self.root}: codebase_version {version!r} is not LeRobot v3 (convert it with LeRobot first)"
            )
        self.fps = float(self.info["fps"])
        self.chunk_size = chunk_size
        self.action_frame = action_frame
        self._resize = resize if resize is not None else np.ascontiguousarray
        features: dict[str, Any] = self.info.get("features", {})
        for key in (state_key, action_key):
            if key not in features:
                raise DatasetError(f"{self.root}: info.json has no feature {key!r} (features: {sorted(features)})")
        info_path = self.root / "meta" / "info.json"
        self._state_columns = pose_columns(features[state_key], state_key, str(info_path))
        self._action_columns = pose_columns(features[action_key], action_key, str(info_path))
        self.cameras = self._select_cameras(features, cameras)
        self.trajectory_camera = trajectory_camera or self.cameras[0].name
        names = [c.name for c in self.cameras]
        if self.trajectory_camera not in names:
            raise DatasetError(f"trajectory camera {self.trajectory_camera!r} is not among the cameras {names}")
        traj_cam = next(c for c in self.cameras if c.name == self.trajectory_camera)
        base_from_camera = traj_cam.extrinsic if extrinsic is None else np.asarray(extrinsic, dtype=np.float64)
        if base_from_camera is None:
            raise DatasetError(
                f"{self.root}: camera {self.trajectory_camera!r} has no recorded extrinsic: pass one (--extrinsic FILE)"
            )
        self.extrinsic = base_from_camera

        self.tasks = self._load_tasks()
        self.episodes = self._load_episodes(episodes, successful_only)
        self._episodes_by_index = {int(e["episode_index"]): e for e in self.episodes}
        self._load_frames(state_key, action_key, load_images)
        self._build_targets(pose_source)

    # --- metadata ----------------------------------------------------------------------------------------------

    def _select_cameras(self, features: dict[str, Any], wanted: Sequence[str] | None) -> list[CameraInfo]:
        available: dict[str, CameraInfo] = {}
        for key, feature in features.items():
            if not key.startswith(IMAGE_PREFIX) or feature.get("dtype") not in ("image", "video"):
                continue
            info = feature.get("info") or {}
            shape = feature["shape"]
            # LeRobot writes (H, W, C) or (C, H, W) depending on version; names say which.
            names = feature.get("names") or ["height", "width", "channel"]
            if names and names[0] in ("channel", "channels"):
                height, width = shape[1], shape[2]
            else:
                height, width = shape[0], shape[1]
            k = info.get("camera.intrinsics")
            t = info.get("camera.extrinsic")
            available[key[len(IMAGE_PREFIX) :]] = CameraInfo(
                name=key[len(IMAGE_PREFIX) :],
                key=key,
                kind=feature["dtype"],
                height=int(height),
                width=int(width),
                intrinsics=None if k is None else np.asarray(k, dtype=np.float64),
                extrinsic=None if t is None else np.asarray(t, dtype=np.float64),
            )
        if not available:
            raise DatasetError(f"{self.root}: info.json has no image or video feature under {IMAGE_PREFIX!r}")
        if wanted is None:
            return list(available.values())
        missing = [n for n in wanted if n not in available]
        if missing:
            raise DatasetError(f"{self.root}: camera(s) {missing} not in the dataset (it has {sorted(available)})")
        return [available[n] for n in wanted]

    def _load_tasks(self) -> dict[int, str]:
        pq = _pyarrow_parquet()
        path = self.root / "meta" / "tasks.parquet"
        if not path.exists():
            raise DatasetError(f"{path} is missing: not a LeRobot v3 dataset")
        table = pq.read_table(path).to_pydict()
        # The task string is pandas' index: a "task" column, or the unnamed "__index_level_0__".
        text_column = "task" if "task" in table else "__index_level_0__"
        if text_column not in table or "task_index" not in table:
            raise DatasetError(f"{path}: expected columns task_index and task, got {sorted(table)}")
        return {int(i): str(t) for i, t in zip(table["task_index"], table[text_column])}

    def _load_episodes(self, selected: Sequence[int] | None, successful_only: bool) -> list[dict[str, Any]]:
        pq = _pyarrow_parquet()
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root}/meta/episodes holds no parquet file: not a LeRobot v3 dataset")
        episodes: list[dict[str, Any]] = []
        for path in files:
            table = pq.read_table(path)
            keep = [c for c in table.column_names if not c.startswith("stats/")]
            episodes += table.select(keep).to_pylist()
        episodes.sort(key=lambda e: e["episode_index"])
        if selected is not None:
            wanted = set(selected)
            episodes = [e for e in episodes if e["episode_index"] in wanted]
            if not episodes:
                raise DatasetError(f"{self.root}: none of the selected episodes {sorted(wanted)} exists")
        if successful_only and any("success" in e for e in episodes):
            kept = [e for e in episodes if e.get("success") is True]
            if not kept:
                raise DatasetError(
                    f"{self.root}: none of its {len(episodes)} episodes is labelled successful (meta/episodes "
                    "'success'): label them when recording, or train on every episode (--episodes all)"
                )
            episodes = kept
        return episodes

    # --- frames ------------------------------------------------------------------------------------------------

    def _data_path(self, chunk: int, file: int) -> Path:
        return self.root / self.info["data_path"].format(chunk_index=chunk, file_index=file)

    def _load_frames(self, state_key: str, action_key: str, load_images: bool) -> None:
        pq = _pyarrow_parquet()
        decoded = self.cameras if load_images else []
        image_keys = [c.key for c in decoded if c.kind == "image"]
        by_file: dict[tuple[int, int], list[dict[str, Any]]] = {}
        for ep in self.episodes:
            by_file.setdefault((ep["data/chunk_index"], ep["data/file_index"]), []).append(ep)

        states, actions, episode_ids, frame_ids, task_ids = [], [], [], [], []
        images: dict[str, list[np.ndarray]] = {c.name: [] for c in decoded}
        for (chunk, file), eps in sorted(by_file.items()):
            path = self._data_path(chunk, file)
            if not path.exists():
                raise DatasetError(f"{path} is missing (named by meta/episodes)")
            columns = ["episode_index", "frame_index", "task_index", state_key, action_key, *image_keys]
            table = pq.read_table(path, columns=columns)
            ep_column = np.asarray(table.column("episode_index").to_numpy())
            frame_column = np.asarray(table.column("frame_index").to_numpy())
            for ep in eps:
                rows = np.flatnonzero(ep_column == ep["episode_index"])
                rows = rows[np.argsort(frame_column[rows], kind="stable")]
                if len(rows) != ep["length"]:
                    raise DatasetError(
                        f"{path}: episode {ep['episode_index']} has {len(rows)} frames, "
                        f"its metadata says {ep['length']}"
                    )
                part = table.take(rows)
                state = np.asarray(part.column(state_key).to_pylist(), dtype=np.float64)
                action = np.asarray(part.column(action_key).to_pylist(), dtype=np.float64)
                states.append(state[:, self._state_columns])
                actions.append(action[:, self._action_columns])
                episode_ids.append(np.full(len(rows), ep["episode_index"]))
                frame_ids.append(np.arange(len(rows)))
                task_ids.append(np.asarray(part.column("task_index").to_numpy()))
                for cam in decoded:
                    if cam.kind == "image":
                        cells = part.column(cam.key).to_pylist()
                        images[cam.name].append(np.stack([self._resize(_decode_image(c, cam.key)) for c in cells]))
                    else:
                        images[cam.name].append(self._read_video_episode(cam, ep))

        self.states = np.concatenate(states)
        self.commanded = np.concatenate(actions)
        self.episode_index = np.concatenate(episode_ids)
        self.frame_index = np.concatenate(frame_ids)
        self.task_index = np.concatenate(task_ids).astype(np.int64)
        unknown = set(np.unique(self.task_index).tolist()) - set(self.tasks)
        if unknown:
            raise DatasetError(f"{self.root}: task_index {sorted(unknown)} not in meta/tasks.parquet")
        self.images = {name: np.concatenate(frames) for name, frames in images.items()}

    def _read_video_episode(self, cam: CameraInfo, ep: dict[str, Any]) -> np.ndarray:
        """Frames of one episode from the camera's MP4, by its from_timestamp locator."""
        import cv2

        prefix = f"videos/{cam.key}/"
        template = self.info.get("video_path")
        if not template:
            raise DatasetError(f"{self.root}: {cam.key} is a video feature but info.json has no video_path")
        path = self.root / template.format(
            video_key=cam.key, chunk_index=ep[prefix + "chunk_index"], file_index=ep[prefix + "file_index"]
        )
        if not path.exists():
            raise DatasetError(f"{path} is missing (named by meta/episodes)")
        capture = cv2.VideoCapture(str(path))
        try:
            if not capture.isOpened():
                raise DatasetError(f"{path}: OpenCV cannot open this video (does this OpenCV build decode its codec?)")
            first = int(round(ep[prefix + "from_timestamp"] * self.fps))
            if first:
                capture.set(cv2.CAP_PROP_POS_FRAMES, first)
            frames = []
            for _ in range(ep["length"]):
                ok, frame = capture.read()
                if not ok:
                    where = f"frame {first + len(frames)} of episode {ep['episode_index']}"
                    raise DatasetError(f"{path}: the video ends before {where}")
                frames.append(self._resize(np.ascontiguousarray(frame[..., ::-1])))
        finally:
            capture.release()
        return np.stack(frames)

    # --- targets -----------------------------------------------------------------------------------------------

    def _build_targets(self, pose_source: PoseSource) -> None:
        """Per-frame action chunks and camera-frame trajectories, vectorised over each episode."""
        H = self.chunk_size
        actions, trajectories = [], []
        bounds = np.flatnonzero(np.diff(self.episode_index)) + 1
        for rows in np.split(np.arange(len(self.states)), bounds):
            extrinsic = self.episode_extrinsic(int(self.episode_index[rows[0]]))
            length = len(rows)
            poses = se3.pose_to_matrix(self.states[rows, :6])
            offsets = np.arange(H + 1)
            future = np.minimum(np.arange(length)[:, None] + offsets[None, :], length - 1)  # (L, H+1)
            seq = poses[future]  # (L, H+1, 4, 4)
            if pose_source == "action":
                # Motion from the measured pose through the commanded targets t .. t+H-1.
                commanded = se3.pose_to_matrix(self.commanded[rows, :6])
                seq = np.concatenate([poses[:, None], commanded[future[:, :H]]], axis=1)
            rel = se3.relative_actions(seq, frame=self.action_frame)  # (L, H, 6)
            gripper = self.commanded[rows, 6][future[:, :H]]  # command of tick t+h-1
            actions.append(np.concatenate([rel, gripper[..., None]], axis=-1))
            trajectories.append(se3.world_to_camera(seq[:, 1:], extrinsic))
        self.actions = np.concatenate(actions).astype(np.float32)
        camera = np.concatenate(trajectories)  # (N, H, 4, 4)
        poses = se3.matrix_to_pose(camera)
        # A camera that sees the tool near a half-turn (a top-down one, say) would get targets whose rotation
        # vector flips sign between nearby poses: unwrap them around the data's mean rotation instead.
        center = se3.so3_log(se3.mean_rotation(camera[..., :3, :3].reshape(-1, 3, 3)))
        poses[..., 3:] = se3.unwrap_rotvec(poses[..., 3:], center)
        self.trajectories = poses.astype(np.float32)

    def episode_extrinsic(self, episode_index: int) -> np.ndarray:
        """base_from_camera of the trajectory camera in that episode: where it was recorded, else the calibration."""
        key = f"cameras/{self.trajectory_camera}/extrinsic"
        recorded = self._episodes_by_index[episode_index].get(key)
        if recorded is None:
            return self.extrinsic
        pose = np.asarray(recorded, dtype=np.float64)
        if pose.shape != (4, 4) or not np.allclose(pose[3], [0, 0, 0, 1]):
            raise DatasetError(f"{self.root}: episode {episode_index}'s {key} is not a 4x4 homogeneous matrix")
        return pose

    def episode_seeds(self) -> list[int] | None:
        """[lowest, highest] scene seed of the episodes, when the recorder stored them (mock datasets)."""
        seeds = [e["seed"] for e in self.episodes if e.get("seed") is not None]
        return [min(seeds), max(seeds)] if seeds else None

    def normalization_stats(self) -> dict[str, dict[str, list[float]]]:
        """q01 / q99 of the action targets (over every chunk step) and of the state, as the policy normalises.

        A dimension that barely varies (rotation about an axis the expert never turns) gets its bounds widened
        to ``MIN_RANGE`` around its middle: scaling float noise up to [-1, 1] would make its target random.
        """
        flat_actions = self.actions.reshape(-1, self.actions.shape[-1]).astype(np.float64)
        action_low, action_high = _quantile_bounds(flat_actions)
        state_low, state_high = _quantile_bounds(model_state(self.states))
        return {
            "action": {
                "q01": action_low.tolist(),
                "q99": action_high.tolist(),
                "mask": [True] * 6 + [False],  # the gripper passes through in [0, 1]
            },
            "state": {"q01": state_low.tolist(), "q99": state_high.tolist()},
        }

    # --- samples -----------------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.states)

    def instruction(self, i: int) -> str:
        return self.tasks[int(self.task_index[i])]

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for a dataset of {len(self)} frames")
        return {
            "images": {name: frames[i] for name, frames in self.images.items()},
            "state": self.states[i].astype(np.float32),
            "instruction": self.instruction(i),
            "actions": self.actions[i],
            "trajectory": self.trajectories[i],
        }
