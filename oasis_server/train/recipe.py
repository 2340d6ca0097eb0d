"""Training recipes: a YAML of TrainConfig fields, plus an optional ``record:`` block for mock demonstrations.

``record: {robot: configs/robot/mock.yaml, episodes: N, seed: S, image_size: P, noise_m: M, hover_noise_m: H,
camera_jitter_m: J, camera_jitter_deg: A, camera_jitter_share: C, tasks_per_scene: K, family_weights: W}``
makes ``oasis-train --recipe`` record N scripted-expert episodes (scene seeds from S) into ``dataset`` first, unless
a dataset is already there. So one command goes from nothing to a trained checkpoint. ``image_size`` (optional)
renders the cameras at P x P (intrinsics scaled): cheaper to record, and still above the model's input size, which
training resizes to. ``noise_m`` (optional) perturbs the arm by up to M metres while recording (DART-style, see
:mod:`oasis_client.sim.demonstrations`); ``hover_noise_m`` (optional) holds it up to H metres beside the points the
expert descends to, now and then (:class:`oasis_client.sim.demonstrations.HoverOffset`); ``camera_jitter_m`` and
``camera_jitter_deg`` (optional) render scenes (a share C of them, default all) from fixed cameras moved by up to J
metres and A degrees off their calibration, labelled in the frame they were really in. ``tasks_per_scene``
(optional, default 1) records each scene with K different tasks; ``family_weights`` (optional, ``{stack: 2}``)
records that many scenes of a family per scene of each other family. ``workers`` (optional, default one per CPU core)
records scenes in that many processes; the dataset is the same.
``adapter`` (optional) overrides settings of the robot config's ``adapter:`` block (``blocks_per_scene: [1, 1]``).

``pretrain: {dataset: DIR, steps: N, record: {...}}`` is a curriculum: the first N steps train on DIR (recorded
first from its own ``record:`` block, as above), the rest on ``dataset``.

``pointing: {robot: CONFIG, steps: N, scenes: K, until: A}`` is a stage before either
(:mod:`oasis_server.train.mock_recipe.pointing`): up to N steps on the first frames of K scenes of that mock robot
config, the trajectory put at the named block, ending early once held-out scenes are pointed at right A of the
time (optional).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import Field, field_validator, model_validator

from oasis_server.config_models import StrictModel
from oasis_server.train.config import TrainConfig
from oasis_server.train.export import scale_intrinsics


class RecordSpec(StrictModel):
    """A recipe's ``record:`` block (see the module's docstring)."""

    robot: str  # robot config YAML (a mock robot)
    episodes: int
    seed: int = 0
    image_size: int | None = None  # render the cameras at this square size instead of the config's
    noise_m: float = 0.0  # perturbation bursts of up to this size while recording
    hover_noise_m: float = 0.0  # offsets of up to this size at the points the expert descends to
    camera_jitter_m: float = 0.0  # fixed cameras moved off their calibration by up to this far, per scene
    camera_jitter_deg: float = 0.0  # ... and turned by up to this many degrees
    camera_jitter_share: float = 1.0  # ... in this share of the scenes
    tasks_per_scene: int = 1  # each scene recorded with this many different tasks
    family_weights: dict[str, int] = Field(default_factory=dict)  # scenes of a family per scene of each other one
    adapter: dict[str, Any] = Field(default_factory=dict)  # overrides of the robot config's adapter: settings
    workers: int | None = None  # recording processes (None: one per CPU core); the dataset is the same

    config_name: ClassVar[str] = "record"
    _MAPPINGS: ClassVar[dict[str, str]] = {
        "adapter": "a mapping of the robot's adapter settings",
        "family_weights": "a mapping of task family to a whole number",
    }

    @field_validator("adapter", "family_weights", mode="before")
    @classmethod
    def _mapping(cls, value: Any, info: Any) -> Any:
        """Left out or empty (``adapter:`` alone reads as null) is no override; anything else but a mapping is
        refused in the words of what the block holds."""
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ValueError(f"record: {info.field_name} must be {cls._MAPPINGS[info.field_name]}")
        return value

    @model_validator(mode="after")
    def _sensible(self) -> RecordSpec:
        if self.episodes < 1:
            raise ValueError(f"record: episodes must be at least 1, got {self.episodes}")
        if self.noise_m < 0:
            raise ValueError(f"record: noise_m must be zero or positive (metres), got {self.noise_m}")
        if self.hover_noise_m < 0:
            raise ValueError(f"record: hover_noise_m must be zero or positive (metres), got {self.hover_noise_m}")
        if self.camera_jitter_m < 0 or self.camera_jitter_deg < 0:
            raise ValueError(
                f"record: camera_jitter_m and camera_jitter_deg must be zero or positive, got {self.camera_jitter_m}"
                f" and {self.camera_jitter_deg}"
            )
        if not 0.0 <= self.camera_jitter_share <= 1.0:
            raise ValueError(f"record: camera_jitter_share must be within [0, 1], got {self.camera_jitter_share}")
        if self.tasks_per_scene < 1:
            raise ValueError(f"record: tasks_per_scene must be at least 1, got {self.tasks_per_scene}")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"record: workers must be at least 1, got {self.workers}")
        return self


def _record_spec(block: Any, where: str) -> RecordSpec:
    """A ``record:`` block -> RecordSpec; errors start with ``where`` (the recipe, and the block it is in)."""
    try:
        return RecordSpec.load(block, "record")
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def load_recipe(
    path: str | None,
    overrides: dict[str, Any],
) -> tuple[TrainConfig, RecordSpec | None, RecordSpec | None]:
    """TrainConfig from the recipe at ``path`` (if any) with ``overrides`` on top; dataset/config/out required.
    Also the record specs of the dataset and of the pretraining dataset, where the recipe has them."""
    data: dict[str, Any] = {}
    record = pretrain_record = None
    if path is not None:
        import yaml

        with open(path) as f:
            loaded = yaml.safe_load(f)
        if not isinstance(loaded, dict):
            raise ValueError(f"{path}: a training recipe must be a YAML mapping")
        data = dict(loaded)
        block = data.pop("record", None)
        if block is not None:
            record = _record_spec(block, str(path))
        pretrain = data.pop("pretrain", None)
        if pretrain is not None:
            if not isinstance(pretrain, dict) or set(pretrain) - {"dataset", "steps", "record"}:
                raise ValueError(f"{path}: pretrain: a mapping of dataset, steps and record, got {pretrain!r}")
            data["pretrain_dataset"] = pretrain.get("dataset")
            data["pretrain_steps"] = pretrain.get("steps", 0)
            if pretrain.get("record") is not None:
                pretrain_record = _record_spec(pretrain["record"], f"{path}: pretrain")
        stage = data.pop("pointing", None)
        if stage is not None:
            known = {"robot", "steps", "scenes", "until"}
            if not isinstance(stage, dict) or set(stage) - known or "robot" not in stage:
                raise ValueError(f"{path}: pointing: a mapping of robot, steps, scenes and until, got {stage!r}")
            data["pointing_robot"] = stage["robot"]
            data["pointing_steps"] = stage.get("steps", 0)
            if "scenes" in stage:
                data["pointing_scenes"] = stage["scenes"]
            if "until" in stage:
                data["pointing_until"] = stage["until"]
    data.update(overrides)
    required = ("dataset", "out") if data.get("init") else ("dataset", "model_config", "out")  # init has a config
    missing = [key for key in required if not data.get(key)]
    if missing:
        flags = {"dataset": "--dataset", "model_config": "--config", "out": "--out"}
        raise ValueError(f"missing {', '.join(flags[k] for k in missing)} (on the command line or in the recipe)")
    try:
        return TrainConfig.from_dict(data), record, pretrain_record
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path or 'training recipe'}: {exc}") from None


def prepare_dataset(dataset: str | Path, record: RecordSpec, progress: bool = True) -> Path:
    """Record the recipe's mock demonstrations into ``dataset`` unless a dataset already exists there."""
    from oasis_client.sim.demonstrations import RECORDER_VERSION, record_episodes
    from oasis_client.sim.robot import MockRobot, RobotConfig

    root = Path(dataset)
    info = root / "meta" / "info.json"
    config = RobotConfig.from_yaml(record.robot)
    config.adapter = {**config.adapter, **record.adapter}
    if info.exists():
        meta = json.loads(info.read_text())
        episodes, fps = meta.get("total_episodes"), meta.get("fps")
        if episodes != record.episodes:
            raise ValueError(
                f"{root} already holds a dataset of {episodes} episodes, the recipe records {record.episodes}: "
                "delete it or point --dataset elsewhere"
            )
        if fps != config.control_hz:
            # An 8-step chunk of a 20 fps dataset is half the motion of one at 10 Hz: a policy trained on it
            # would move at the wrong pace on this robot.
            raise ValueError(
                f"{root} was recorded at {fps} fps, {record.robot} runs at {config.control_hz:g} Hz: delete it "
                "or point --dataset elsewhere"
            )
        recorded = meta.get("oasis", {}).get("robot_settings")
        wanted = json.loads(json.dumps(config.adapter))
        if recorded is not None and recorded != wanted:
            changed = sorted(k for k in {*recorded, *wanted} if recorded.get(k) != wanted.get(k))
            raise ValueError(
                f"{root} was recorded with other settings than {record.robot} has ({', '.join(changed)}): delete it "
                "or point --dataset elsewhere"
            )
        made = meta.get("oasis", {}).get("recording")  # absent in datasets from before it was stored
        asked = {
            "noise_m": record.noise_m,
            "hover_noise_m": record.hover_noise_m,
            "camera_jitter_m": record.camera_jitter_m,
            "camera_jitter_deg": record.camera_jitter_deg,
            "camera_jitter_share": record.camera_jitter_share,
            "tasks_per_scene": record.tasks_per_scene,
            "family_weights": record.family_weights,
        }
        # A setting the dataset does not record predates it, and was recorded at its default.
        defaults = {k: RecordSpec.model_fields[k].get_default(call_default_factory=True) for k in asked}
        changed = [k for k, v in asked.items() if made is not None and made.get(k, defaults[k]) != v]
        if changed:
            raise ValueError(
                f"{root} was recorded with other record: settings than the recipe's ({', '.join(changed)}): delete "
                "it or point --dataset elsewhere"
            )
        version = (made or {}).get("recorder", 1)
        if version != RECORDER_VERSION:
            raise ValueError(
                f"{root} was recorded by an older recorder (version {version}, this one is {RECORDER_VERSION}) and "
                "holds other demonstrations than the recipe's: delete it or point --dataset elsewhere"
            )
        return root
    if record.image_size is not None:
        for cam in config.cameras:
            if cam.intrinsics is not None:
                scaled = scale_intrinsics(np.asarray(cam.intrinsics), cam.height, cam.width, record.image_size)
                cam.intrinsics = scaled.tolist()
            cam.width = cam.height = record.image_size
    if config.robot != "mock":
        raise ValueError(f"{record.robot}: a recipe can only record the mock robot's expert, not {config.robot!r}")
    robot = MockRobot(config, seed=record.seed)
    workers = record.workers or len(os.sched_getaffinity(0))
    record_episodes(
        robot,
        record.episodes,
        root,
        seed=record.seed,
        progress=progress,
        noise_m=record.noise_m,
        hover_noise_m=record.hover_noise_m,
        camera_jitter_m=record.camera_jitter_m,
        camera_jitter_deg=record.camera_jitter_deg,
        camera_jitter_share=record.camera_jitter_share,
        tasks_per_scene=record.tasks_per_scene,
        family_weights=record.family_weights,
        workers=workers,
    )
    return root


def prepare_datasets(
    cfg: TrainConfig, record: RecordSpec | None, pretrain_record: RecordSpec | None, progress: bool = True
) -> None:
    """Record what the recipe records (the pretraining dataset first) where it is not there yet."""
    if pretrain_record is not None and cfg.pretrain_dataset:
        prepare_dataset(cfg.pretrain_dataset, pretrain_record, progress)
    if record is not None:
        prepare_dataset(cfg.dataset, record, progress)
