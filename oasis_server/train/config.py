"""``TrainConfig``: everything one ``oasis-train`` run depends on (saved with its training state)."""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator, model_validator

from oasis_server.config_models import StrictModel
from oasis_server.model.losses import LOSS_KINDS, LossKind

Variant = Literal["oasis", "no_traj"]
POINTING_CHECK_EVERY = 250  # steps between the pointing stage's held-out checks under pointing_until


class TrainConfig(StrictModel):
    """Everything one training run depends on (saved with the training state, so a resume can check it)."""

    dataset: str
    # The model config YAML; ignored when ``init`` gives a checkpoint (its config is used). ``model_config`` in a
    # recipe and in the saved state: pydantic keeps that attribute name for itself.
    model_config_path: str | None = Field(default=None, alias="model_config")
    out: str
    steps: int = 2000
    batch_size: int = 32  # samples per optimizer step, split evenly across the processes under torchrun
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup_steps: int | None = None  # None = 5% of steps
    min_lr_ratio: float = 0.0  # the cosine ends at lr * min_lr_ratio
    traj_weight: float = 0.1  # lambda
    loss: LossKind = "l1"  # the paper's; "mse" for a model trained from scratch (see model.losses)
    grad_clip: float = 1.0
    seed: int = 0
    save_every: int = 500
    # None: "ee" from scratch, a trained init checkpoint's own frame when fine-tuning
    action_frame: Literal["ee", "base"] | None = None
    pose_source: Literal["state", "action"] = "state"
    # "successful": where meta/episodes labels success (recorded rollouts), only those episodes; "all": every one
    episodes: Literal["successful", "all"] = "successful"
    camera_map: dict[str, str] = Field(default_factory=dict)  # model camera -> dataset camera (default: same name)
    extrinsic: str | None = None  # JSON file with the trajectory camera's base_from_camera
    init: str | None = None  # a checkpoint to fine-tune (LoRA on the VLM)
    lora_rank: int = 16
    lora_alpha: float = 32.0
    variant: Variant = "oasis"  # "no_traj": the w/o Traj. ablation
    shift_pixels: int = 0  # random image translation (augmentation), in model pixels
    # A curriculum: the first ``pretrain_steps`` steps sample ``pretrain_dataset`` (simpler demonstrations, such as
    # the mock's one-block scenes), the rest ``dataset``. Normalisation comes from ``dataset``; the word tokenizer
    # of a model trained from scratch covers the tasks of both.
    pretrain_dataset: str | None = None
    pretrain_steps: int = 0
    # A first stage before any step on the demonstrations (pointing.py): ``pointing_steps`` steps on the first
    # frames of ``pointing_scenes`` scenes of the mock robot config ``pointing_robot``, the trajectory put at the
    # block the prompt names; what a pretrained VLM would have brought. With ``pointing_until`` > 0 the stage ends
    # early once its held-out nearest-is-named (checked every POINTING_CHECK_EVERY steps) reaches it: when the colour
    # look-up appears varies by 1000 steps and more between runs, so a fixed length is either short or wasteful.
    pointing_robot: str | None = None
    pointing_scenes: int = 1500
    pointing_steps: int = 0
    pointing_until: float = 0.0
    threads: int | None = None  # torch CPU threads
    resume: bool = False  # continue from the training state beside ``out``

    config_name: ClassVar[str] = "train config"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Build from a recipe's (or a saved state's) mapping; unknown keys raise ValueError naming them."""
        return cls.load(data)

    @field_validator("loss", mode="before")
    @classmethod
    def _known_loss(cls, loss: Any) -> Any:
        if loss not in LOSS_KINDS:
            raise ValueError(f"train config: loss must be one of {LOSS_KINDS}, got {loss!r}")
        return loss

    @model_validator(mode="after")
    def _consistent(self) -> TrainConfig:
        if not 0 <= self.pretrain_steps < self.steps:
            raise ValueError(
                f"train config: pretrain_steps must be in [0, steps {self.steps}), got {self.pretrain_steps}"
            )
        if bool(self.pretrain_steps) != bool(self.pretrain_dataset):
            raise ValueError("train config: pretrain_dataset and pretrain_steps go together (both set or neither)")
        if self.pointing_steps < 0 or self.pointing_scenes < 1:
            raise ValueError(
                f"train config: pointing_steps must be >= 0 and pointing_scenes >= 1, got "
                f"{self.pointing_steps} and {self.pointing_scenes}"
            )
        if bool(self.pointing_steps) != bool(self.pointing_robot):
            raise ValueError("train config: pointing_robot and pointing_steps go together (both set or neither)")
        if not 0.0 <= self.pointing_until <= 1.0:
            raise ValueError(
                f"train config: pointing_until is a share of held-out scenes in [0, 1], got {self.pointing_until}"
            )
        if self.pointing_steps and self.variant == "no_traj":
            raise ValueError(
                "train config: the w/o Traj. ablation has no trajectory to point with: drop pointing_steps"
            )
        return self

    @property
    def warmup(self) -> int:
        return self.warmup_steps if self.warmup_steps is not None else max(1, self.steps // 20)
