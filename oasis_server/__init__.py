"""OASIS serve: the GPU-side inference server for the OASIS visuomotor policy."""

__version__ = "0.1.0"

from pathlib import Path

# What oasis-serve serves without --ckpt: a tiny OASIS trained on the mock robot (configs/train/oasis-tiny-mock.yaml).
BUNDLED_CHECKPOINT = Path(__file__).parent / "assets" / "oasis-tiny-mock.safetensors"


def checkpoint_to_load(ckpt: str | None, bundled: Path = BUNDLED_CHECKPOINT) -> str:
    """``--ckpt`` as given, or the bundled checkpoint where none is; a ValueError names the file that is missing."""
    if ckpt is None:
        if not bundled.is_file():
            raise ValueError(
                f"no --ckpt given, and this install has no bundled checkpoint ({bundled.name}): pass --ckpt FILE"
            )
        return str(bundled)
    if not Path(ckpt).is_file():
        raise ValueError(f"--ckpt {ckpt}: no such file")
    return ckpt
