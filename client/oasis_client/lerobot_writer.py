"""LeRobot v3.0 dataset writer: episodes of images, end-effector state and commanded targets.

Layout written (the one LeRobot ``v3.0`` reads)::

    meta/info.json                                  fps, features (camera calibration in each image feature's info)
    meta/tasks.parquet                              task (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet        one row per episode: length, tasks, file locators, stats
    meta/stats.json                                 min / max / mean / std / count / q01 / q99 per feature
    data/chunk-CCC/file-FFF.parquet                 frames of many episodes (images as PNG structs)
    videos/<key>/chunk-CCC/file-FFF.mp4             only with ``video=True``: frames of many episodes per camera

``observation.state`` and ``action`` are float32[7] ``[x, y, z, rx, ry, rz, gripper]`` in the robot base frame:
the measured end-effector pose, and the absolute pose + gripper command sent at that tick. Relative actions are
derived from consecutive states by the training reader, so either action frame can be trained from one recording.
More per-frame columns (a recorded rollout's chunk, holds, latency) are declared as :class:`Feature` s; a frame may
name its own task (the operator changed the instruction mid-episode).

pyarrow (and OpenCV for PNG / MP4 encoding) are imported lazily: they are the client's ``record`` extra.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from oasis_client.robots.base import CameraConfig

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
CHUNKS_SIZE = 1000  # files per chunk directory, LeRobot's default
POSE_NAMES = ["x", "y", "z", "rx", "ry", "rz", "gripper"]
IMAGE_KEY_PREFIX = "observation.images."
STATE_KEY = "observation.state"
ACTION_KEY = "action"
FEATURE_DTYPES = ("float32", "int64", "bool", "string")
INDEX_FEATURES = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}


def import_pyarrow() -> tuple[Any, Any]:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ImportError(
            "writing a LeRobot dataset needs pyarrow: pip install 'oasis-client[record]' (or pip install pyarrow)"
        ) from None
    return pa, pq


def _cv2() -> Any:
    try:
        import cv2
    except ImportError:
        raise ImportError(
            "encoding dataset images needs OpenCV: pip install 'oasis-client[record]' "
            "(or pip install opencv-python-headless)"
        ) from None
    return cv2


def encode_png(image_rgb: np.ndarray) -> bytes:
    """HxWx3 uint8 RGB -> PNG bytes (lossless, so a recording reads back bit-exact)."""
    cv2 = _cv2()
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image_rgb[..., ::-1]))
    if not ok:
        raise ValueError(f"PNG encoding failed for an image of shape {image_rgb.shape}")
    return buf.tobytes()


def _numeric_stats(values: np.ndarray) -> dict[str, list[float]]:
    """(N, D) -> LeRobot's per-feature stats plus the q01 / q99 the policy normalises with."""
    values = values.astype(np.float64)
    return {
        "min": values.min(axis=0).tolist(),
        "max": values.max(axis=0).tolist(),
        "mean": values.mean(axis=0).tolist(),
        "std": values.std(axis=0).tolist(),
        "count": [int(values.shape[0])],
        "q01": np.quantile(values, 0.01, axis=0).tolist(),
        "q99": np.quantile(values, 0.99, axis=0).tolist(),
    }


@dataclass
class _ImageMoments:
    """Running per-channel sums of pixels scaled to [0, 1] (LeRobot stores image stats as (C, 1, 1))."""

    count: int = 0
    total: np.ndarray = field(default_factory=lambda: np.zeros(3))
    total_sq: np.ndarray = field(default_factory=lambda: np.zeros(3))
    low: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    high: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))

    def add(self, image: np.ndarray) -> None:
        pixels = image.reshape(-1, 3).astype(np.float64) / 255.0
        self.count += pixels.shape[0]
        self.total += pixels.sum(axis=0)
        self.total_sq += (pixels * pixels).sum(axis=0)
        self.low = np.minimum(self.low, pixels.min(axis=0))
        self.high = np.maximum(self.high, pixels.max(axis=0))

    def stats(self, frames: int) -> dict[str, Any]:
        mean = self.total / self.count
        std = np.sqrt(np.maximum(self.total_sq / self.count - mean * mean, 0.0))

        def channel_first(v: np.ndarray) -> list[list[list[float]]]:
            return [[[float(x)]] for x in v]

        return {
            "min": channel_first(self.low),
            "max": channel_first(self.high),
            "mean": channel_first(mean),
            "std": channel_first(std),
            "count": [frames],
        }


@dataclass(frozen=True)
class Feature:
    """A per-frame column beyond the images, state and action, as LeRobot's info.json declares it: shape (1,) is a
    scalar, (N,) a vector, (H, N) a matrix."""

    dtype: str  # one of FEATURE_DTYPES (meta/stats.json covers the images, state and action only)
    shape: tuple[int, ...]
    names: list[str] | None = None

    def __post_init__(self) -> None:
        if self.dtype not in FEATURE_DTYPES:
            raise ValueError(f"feature dtype must be one of {FEATURE_DTYPES}, got {self.dtype!r}")
        if not 1 <= len(self.shape) <= 2 or any(n < 1 for n in self.shape):
            raise ValueError(f"feature shape must be (N,) or (H, N) with positive sizes, got {self.shape}")
        if self.dtype == "string" and self.shape != (1,):
            raise ValueError(f"a string feature is a scalar: shape (1,), got {self.shape}")

    @property
    def scalar(self) -> bool:
        return self.shape == (1,)


@dataclass
class DatasetSummary:
    """What a finished recording holds."""

    root: Path
    episodes: int
    frames: int
    tasks: list[str]
    fps: int


class DatasetWriter:
    """Writes a LeRobot v3.0 dataset, one episode at a time.

    Frames go to memory with :meth:`add_frame`; :meth:`save_episode` appends the episode to the current data file
    (rolling to a new file past ``data_file_size_mb``); :meth:`finalize` writes the metadata. Use as a context
    manager so an interrupted recording still leaves a readable dataset of the episodes saved so far.
    """

    def __init__(
        self,
        root: str | Path,
        fps: int,
        cameras: Sequence[CameraConfig],
        robot_type: str,
        *,
        video: bool = False,
        data_file_size_mb: int = 100,
        video_file_size_mb: int = 200,
        overwrite: bool = False,
        robot_settings: dict[str, Any] | None = None,
        recording: dict[str, Any] | None = None,
        features: Mapping[str, Feature] | None = None,
    ) -> None:
        if fps <= 0:
            raise ValueError(f"fps must be a positive integer, got {fps}")
        if not cameras:
            raise ValueError("a dataset needs at least one camera")
        self.root = Path(root)
        if (self.root / INFO_PATH).exists() or (self.root.exists() and any(self.root.iterdir())):
            if not overwrite:
                raise FileExistsError(f"{self.root} is not empty: choose a new directory or pass overwrite=True")
            if not (self.root / INFO_PATH).exists():
                raise FileExistsError(f"{self.root} is not empty and holds no LeRobot dataset: refusing to delete it")
            shutil.rmtree(self.root)
        (self.root / "meta").mkdir(parents=True, exist_ok=True)
        self.pa, self.pq = import_pyarrow()
        self.fps = int(fps)
        self.cameras = list(cameras)
        self.robot_type = robot_type
        self.robot_settings = robot_settings
        self.recording = recording
        self.video = video
        self.data_file_size_bytes = data_file_size_mb * 1024 * 1024
        self.video_file_size_bytes = video_file_size_mb * 1024 * 1024
        self._image_keys = {cam.name: IMAGE_KEY_PREFIX + cam.name for cam in self.cameras}
        self.features = dict(features or {})
        taken = {*INDEX_FEATURES, STATE_KEY, ACTION_KEY, *self._image_keys.values()}
        clash = sorted(taken & set(self.features))
        if clash:
            raise ValueError(f"features {clash} are the writer's own columns")
        self._schema = self._build_schema()
        self._frames: list[dict[str, Any]] = []
        self._episodes: list[dict[str, Any]] = []
        self._tasks: dict[str, int] = {}
        self._states: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._image_moments = {cam.name: _ImageMoments() for cam in self.cameras}
        self._total_frames = 0
        self._data_file = 0
        self._data_writer: Any = None
        self._video_file = 0
        self._video_writers: dict[str, Any] = {}
        self._video_frames = 0  # frames in the current video file of every camera
        self._finalized = False

    # --- recording -------------------------------------------------------------------------------------------

    def add_frame(
        self,
        images: Mapping[str, np.ndarray],
        state: np.ndarray,
        action: np.ndarray,
        extra: Mapping[str, Any] | None = None,
        task: str | None = None,
    ) -> None:
        """Buffer one tick: an RGB image per camera, the measured state and the command sent; ``extra`` holds a
        value for each declared :class:`Feature`; ``task`` is this frame's, when not the episode's."""
        missing = set(self._image_keys) - set(images)
        if missing:
            raise ValueError(f"add_frame: no image for camera(s) {sorted(missing)}")
        state = np.asarray(state, dtype=np.float32).reshape(-1)
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if state.shape != (7,) or action.shape != (7,):
            raise ValueError(f"add_frame: state and action must be float32[7], got {state.shape} and {action.shape}")
        frame: dict[str, Any] = {STATE_KEY: state, ACTION_KEY: action}
        for cam in self.cameras:
            image = np.asarray(images[cam.name])
            if image.dtype != np.uint8 or image.shape != (cam.height, cam.width, 3):
                raise ValueError(
                    f"add_frame: camera {cam.name!r} image must be uint8 ({cam.height}, {cam.width}, 3), "
                    f"got {image.dtype} {image.shape}"
                )
            frame[cam.name] = image
        frame["extra"] = self._check_extra(extra or {})
        frame["task"] = task
        self._frames.append(frame)

    def _check_extra(self, extra: Mapping[str, Any]) -> dict[str, Any]:
        if set(extra) != set(self.features):
            raise ValueError(
                f"add_frame: extra values for {sorted(extra)}, the dataset declares features {sorted(self.features)}"
            )
        checked: dict[str, Any] = {}
        for key, feature in self.features.items():
            value = extra[key]
            if feature.dtype == "string":
                if not isinstance(value, str):
                    raise ValueError(f"add_frame: feature {key!r} must be a str, got {type(value).__name__}")
                checked[key] = value
                continue
            array = np.asarray(value, dtype=feature.dtype)
            if array.shape != feature.shape and not (feature.scalar and array.shape == ()):
                raise ValueError(f"add_frame: feature {key!r} must have shape {feature.shape}, got {array.shape}")
            checked[key] = array.reshape(() if feature.scalar else feature.shape)
        return checked

    def discard_episode(self) -> None:
        """Drop the frames buffered since the last saved episode."""
        self._frames.clear()

    def save_episode(self, task: str, extra: Mapping[str, Any] | None = None) -> int:
        """Write the buffered frames as one episode of ``task``; returns its episode index.

        ``extra`` adds columns to the episode's metadata row (scalars such as ``success``, ``seed``; nested lists
        of numbers such as a 4x4 extrinsic). Frames that named
        a task of their own keep it; the episode's ``tasks`` lists every task its frames have, in order.
        """
        if not self._frames:
            raise ValueError("save_episode: no frames were added")
        if not task:
            raise ValueError("save_episode: the task (instruction) must not be empty")
        episode_index = len(self._episodes)
        frame_tasks = [f["task"] or task for f in self._frames]
        tasks = list(dict.fromkeys(frame_tasks))
        task_indices = [self._tasks.setdefault(t, len(self._tasks)) for t in frame_tasks]
        length = len(self._frames)
        start = self._total_frames
        states = np.stack([f[STATE_KEY] for f in self._frames])
        actions = np.stack([f[ACTION_KEY] for f in self._frames])

        columns: dict[str, Any] = {
            "timestamp": (np.arange(length) / self.fps).astype(np.float32),
            "frame_index": np.arange(length, dtype=np.int64),
            "episode_index": np.full(length, episode_index, dtype=np.int64),
            "index": np.arange(start, start + length, dtype=np.int64),
            "task_index": np.asarray(task_indices, dtype=np.int64),
            STATE_KEY: states,
            ACTION_KEY: actions,
        }
        for key, feature in self.features.items():
            values = [f["extra"][key] for f in self._frames]
            columns[key] = values if feature.dtype == "string" else np.stack(values)
        episode: dict[str, Any] = {
            "episode_index": episode_index,
            "tasks": tasks,
            "length": length,
            "dataset_from_index": start,
            "dataset_to_index": start + length,
        }
        if self.video:
            self._roll_video_files_if_full()
            episode.update(self._write_video(length))
        else:
            for cam in self.cameras:
                pngs = [{"bytes": encode_png(f[cam.name]), "path": None} for f in self._frames]
                columns[self._image_keys[cam.name]] = pngs
        for cam in self.cameras:
            for f in self._frames:
                self._image_moments[cam.name].add(f[cam.name])

        table = self._to_table(columns)
        self._roll_data_file_if_full()
        if self._data_writer is None:
            path = self.root / DATA_PATH.format(**self._chunk_file(self._data_file))
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = self.pq.ParquetWriter(path, self._schema)
        self._data_writer.write_table(table)
        episode.update({f"data/{k}": v for k, v in self._chunk_file(self._data_file).items()})
        episode.update({f"meta/episodes/{k}": v for k, v in self._chunk_file(0).items()})
        for key, values in ((STATE_KEY, states), (ACTION_KEY, actions)):
            for stat, value in _numeric_stats(values).items():
                episode[f"stats/{key}/{stat}"] = value

        for k, v in (extra or {}).items():
            episode[k] = v

        self._episodes.append(episode)
        self._states.append(states)
        self._actions.append(actions)
        self._total_frames += length
        self._frames.clear()
        return episode_index

    def finalize(self) -> DatasetSummary:
        """Close the data / video files and write meta/ (info, tasks, episodes, stats). Idempotent."""
        if not self._finalized:
            self._frames.clear()
            self._close_data_file()
            self._close_videos()
            if not self._episodes:
                raise ValueError(f"{self.root}: no episode was saved, nothing to finalize")
            self._write_tasks()
            self._write_episodes()
            self._write_stats()
            self._write_info()
            self._finalized = True
        return DatasetSummary(self.root, len(self._episodes), self._total_frames, list(self._tasks), self.fps)

    @property
    def saved_episodes(self) -> int:
        return len(self._episodes)

    def close(self) -> DatasetSummary | None:
        """:meth:`finalize` when an episode was saved; else close the files (None: the directory holds no dataset)."""
        if self._episodes:
            return self.finalize()
        self._close_data_file()
        self._close_videos()
        return None

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- files -------------------------------------------------------------------------------------------------

    @staticmethod
    def _chunk_file(file_number: int) -> dict[str, int]:
        return {"chunk_index": file_number // CHUNKS_SIZE, "file_index": file_number % CHUNKS_SIZE}

    def _build_schema(self) -> Any:
        pa = self.pa
        types = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_(), "string": pa.string()}
        fields = [pa.field(name, types[dtype]) for name, dtype in INDEX_FEATURES.items()]
        fields += [pa.field(STATE_KEY, pa.list_(pa.float32(), 7)), pa.field(ACTION_KEY, pa.list_(pa.float32(), 7))]
        for key, feature in self.features.items():
            arrow = types[feature.dtype]
            if not feature.scalar:
                for size in reversed(feature.shape):  # (H, N): H fixed-size lists of N
                    arrow = pa.list_(arrow, size)
            fields.append(pa.field(key, arrow))
        if not self.video:
            image = pa.struct([pa.field("bytes", pa.binary()), pa.field("path", pa.string())])
            fields += [pa.field(key, image) for key in self._image_keys.values()]
        return pa.schema(fields)

    def _to_table(self, columns: Mapping[str, Any]) -> Any:
        pa = self.pa
        arrays = []
        for f in self._schema:
            value = columns[f.name]
            if pa.types.is_fixed_size_list(f.type):
                sizes, leaf = [], f.type
                while pa.types.is_fixed_size_list(leaf):
                    sizes.append(leaf.list_size)
                    leaf = leaf.value_type
                array = pa.array(np.asarray(value, dtype=leaf.to_pandas_dtype()).reshape(-1), leaf)
                for size in reversed(sizes):
                    array = pa.FixedSizeListArray.from_arrays(array, size)
                arrays.append(array)
            else:
                arrays.append(pa.array(value, f.type))
        return pa.Table.from_arrays(arrays, schema=self._schema)

    def _roll_data_file_if_full(self) -> None:
        if self._data_writer is None:
            return
        path = self.root / DATA_PATH.format(**self._chunk_file(self._data_file))
        # Row groups are flushed on write, so the on-disk size is current.
        if path.stat().st_size >= self.data_file_size_bytes:
            self._close_data_file()
            self._data_file += 1

    def _close_data_file(self) -> None:
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None

    def _write_video(self, length: int) -> dict[str, Any]:
        """Append the buffered frames to every camera's current MP4; returns the episode's video locators."""
        cv2 = _cv2()
        locators: dict[str, Any] = {}
        start = self._video_frames
        for cam in self.cameras:
            key = self._image_keys[cam.name]
            writer = self._video_writers.get(cam.name)
            if writer is None:
                path = self.root / VIDEO_PATH.format(video_key=key, **self._chunk_file(self._video_file))
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (cam.width, cam.height))
                if not writer.isOpened():
                    raise RuntimeError(f"OpenCV could not open an MP4 writer for {path}")
                self._video_writers[cam.name] = writer
            for f in self._frames:
                writer.write(np.ascontiguousarray(f[cam.name][..., ::-1]))
            locators.update({f"videos/{key}/{k}": v for k, v in self._chunk_file(self._video_file).items()})
            locators[f"videos/{key}/from_timestamp"] = start / self.fps
            locators[f"videos/{key}/to_timestamp"] = (start + length) / self.fps
        self._video_frames += length
        return locators

    def _roll_video_files_if_full(self) -> None:
        for cam in self.cameras:
            key = self._image_keys[cam.name]
            path = self.root / VIDEO_PATH.format(video_key=key, **self._chunk_file(self._video_file))
            if path.exists() and path.stat().st_size >= self.video_file_size_bytes:
                self._close_videos()
                self._video_file += 1
                self._video_frames = 0
                return

    def _close_videos(self) -> None:
        for writer in self._video_writers.values():
            writer.release()
        self._video_writers.clear()

    def _write_tasks(self) -> None:
        pa = self.pa
        names = list(self._tasks)
        table = pa.table({"task_index": pa.array([self._tasks[n] for n in names], pa.int64()), "task": names})
        # pandas metadata makes ``pd.read_parquet`` (what LeRobot uses) return the task string as the index.
        pandas_meta = {
            "index_columns": ["task"],
            "column_indexes": [],
            "columns": [
                {"name": name, "field_name": name, "pandas_type": pandas, "numpy_type": numpy, "metadata": None}
                for name, pandas, numpy in (("task_index", "int64", "int64"), ("task", "unicode", "object"))
            ],
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.0",
        }
        table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
        self.pq.write_table(table, self.root / TASKS_PATH)

    def _write_episodes(self) -> None:
        pa = self.pa
        keys: list[str] = []
        for ep in self._episodes:
            keys += [k for k in ep if k not in keys]
        columns = {k: [ep.get(k) for ep in self._episodes] for k in keys}
        path = self.root / EPISODES_PATH.format(**self._chunk_file(0))
        path.parent.mkdir(parents=True, exist_ok=True)
        self.pq.write_table(pa.table(columns), path)

    def _write_stats(self) -> None:
        stats: dict[str, Any] = {
            STATE_KEY: _numeric_stats(np.concatenate(self._states)),
            ACTION_KEY: _numeric_stats(np.concatenate(self._actions)),
        }
        for cam in self.cameras:
            stats[self._image_keys[cam.name]] = self._image_moments[cam.name].stats(self._total_frames)
        (self.root / STATS_PATH).write_text(json.dumps(stats, indent=2))

    def _write_info(self) -> None:
        features: dict[str, Any] = {}
        for cam in self.cameras:
            info: dict[str, Any] = {
                "camera.intrinsics": cam.intrinsics,  # 3x3 K in pixels at this feature's width x height
                "camera.extrinsic": cam.extrinsic,  # 4x4 base_from_camera, OpenCV camera axes
            }
            if self.video:
                info.update(
                    {
                        "video.fps": self.fps,
                        "video.codec": "mpeg4",  # as LeRobot names it (ffmpeg's name) for OpenCV's fourcc mp4v
                        "video.pix_fmt": "yuv420p",
                        "video.height": cam.height,
                        "video.width": cam.width,
                        "video.channels": 3,
                        "video.is_depth_map": False,
                        "has_audio": False,
                    }
                )
            features[self._image_keys[cam.name]] = {
                "dtype": "video" if self.video else "image",
                "shape": [cam.height, cam.width, 3],
                "names": ["height", "width", "channel"],
                "info": info,
            }
        for key in (STATE_KEY, ACTION_KEY):
            features[key] = {"dtype": "float32", "shape": [7], "names": POSE_NAMES}
        for key, feature in self.features.items():
            features[key] = {"dtype": feature.dtype, "shape": list(feature.shape), "names": feature.names}
        for name, dtype in INDEX_FEATURES.items():
            features[name] = {"dtype": dtype, "shape": [1], "names": None}
        info_json = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self._episodes),
            "total_frames": self._total_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": self.data_file_size_bytes // (1024 * 1024),
            "video_files_size_in_mb": self.video_file_size_bytes // (1024 * 1024),
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video else None,
            "features": features,
            # Not a LeRobot field (its loader ignores unknown keys): how state and action are to be read.
            "oasis": {
                "state": "measured end-effector pose in the robot base frame [x, y, z, axis-angle, gripper]",
                "action": "commanded absolute end-effector pose in the base frame + gripper command (0 open, 1 closed)",
                **({"robot_settings": self.robot_settings} if self.robot_settings is not None else {}),
                **({"recording": self.recording} if self.recording is not None else {}),
            },
        }
        (self.root / INFO_PATH).write_text(json.dumps(info_json, indent=2))
