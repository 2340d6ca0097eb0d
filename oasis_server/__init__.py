"""OASIS serve: the GPU-side inference server for the OASIS visuomotor policy."""

__version__ = "0.1.0"

from pathlib import Path

# What oasis-serve serves without --ckpt: a tiny OASIS trained on the mock robot (configs/train/oasis-tiny-mock.yaml).
BUNDLED_CHECKPOINT = Path(__file__).parent / "assets" / "oasis-tiny-mock.safetensors"
