"""Shape buckets of a compiled forward (torch-free, so the CLI can name them without importing torch).

A compiled forward is specialised to its input shapes, so the Policy pads prompts to one of a few lengths (the
prompt template's own tokens + one of ``PROMPT_BUCKETS`` instruction tokens) and batches to 1, 2, 4, 8 (up to
the largest batch), and warms every (prompt x batch) bucket up before serving.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

COMPILE_MODES = ("off", "default", "reduce-overhead", "max-autotune")  # torch.compile's modes, and off
# 16..128 holds LIBERO's and DROID's instructions (a few to ~40 words) in Qwen's BPE and in the test models' byte
# tokenizer (a token per byte) alike; a longer instruction pads to a multiple of the largest (and compiles once).
PROMPT_BUCKETS = (16, 32, 64, 128)


def batch_buckets(max_batch: int) -> tuple[int, ...]:
    """1, 2, 4, 8, ... below ``max_batch``, then ``max_batch`` itself."""
    return (*(1 << k for k in range(max_batch.bit_length()) if 1 << k < max_batch), max_batch)


def bucket(n: int, sizes: Sequence[int]) -> int:
    """The smallest of ``sizes`` (ascending) that holds ``n``; beyond the largest, a multiple of it."""
    for size in sizes:
        if size >= n:
            return size
    return sizes[-1] * math.ceil(n / sizes[-1])
