"""Model cost on CPU: the tiny OASIS's encode-predict-decode latency, and the full model's memory.

Latency (random weights built on the fly, batch 1 and batch 4): the bare `OASIS.forward` on ready tensors
is the baseline measured in the same process, interleaved call by call with `Policy.infer` (which adds
resize, normalisation, tokenisation and postprocessing), reported as a ratio to it. On a shared machine use
`--threads 1`: two intra-op threads stall whenever another process holds the second core. Memory: oasis-base
built on the meta device (no RAM, no init):
parameters x bytes in fp32 and bf16, plus the peak of live activation tensors during a meta forward pass.
Not a test: it prints figures and never gates on them.

    python benchmarks/model_cpu.py [--iterations 200] [--threads N] [--frame 224]
"""

from __future__ import annotations

import argparse
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

from oasis_server.checkpoint.normalization import Normalization
from oasis_server.model.config import OasisConfig
from oasis_server.model.oasis import OASIS
from oasis_server.model.params import build_on_meta, format_breakdown, param_breakdown
from oasis_server.policy import Observation, Policy
from oasis_server.tokenizer import build_byte_tokenizer

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "model"


def percentiles(samples_ms: list[float]) -> tuple[float, float]:
    return float(np.percentile(samples_ms, 50)), float(np.percentile(samples_ms, 90))


def time_interleaved(fns: list[Callable[[], Any]], iterations: int) -> list[list[float]]:
    """ms per call of each fn, alternating them so that load from other processes hits all alike."""
    samples: list[list[float]] = [[] for _ in fns]
    for _ in range(iterations):
        for fn, out in zip(fns, samples):
            start = time.perf_counter()
            fn()
            out.append((time.perf_counter() - start) * 1e3)
    return samples


def observations(cfg: OasisConfig, n: int, frame: int) -> list[Observation]:
    rng = np.random.default_rng(0)
    return [
        Observation(
            images={c: rng.integers(0, 256, (frame, frame, 3), dtype=np.uint8) for c in cfg.cameras},
            state=np.array([0.45, 0.0, 0.3, 3.1, 0.0, 0.0, 0.0], np.float32),
            instruction="put the black bowl on the plate",
        )
        for _ in range(n)
    ]


class LiveActivations(TorchDispatchMode):
    """Tracks bytes of tensors created by ops (not parameters) while they are alive; keeps the peak."""

    def __init__(self) -> None:
        super().__init__()
        self.live = 0
        self.peak = 0

    def _release(self, nbytes: int) -> None:
        self.live -= nbytes

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        out = func(*args, **(kwargs or {}))
        inputs = {id(t) for t in tree_leaves((args, kwargs)) if isinstance(t, torch.Tensor)}
        for t in tree_leaves(out):
            # Views and in-place results share memory that is already counted.
            if isinstance(t, torch.Tensor) and not t._is_view() and id(t) not in inputs:
                nbytes = t.numel() * t.element_size()
                self.live += nbytes
                self.peak = max(self.peak, self.live)
                weakref.finalize(t, self._release, nbytes)
        return out


def meta_activation_peak(cfg: OasisConfig, dtype: torch.dtype, prompt_tokens: int = 56) -> int:
    """Peak bytes of live activations for one batch-1 forward of `cfg`, traced with fake (meta-backed) tensors.

    Fake rather than plain meta tensors: transformers skips its data-dependent mask checks for them.
    """
    model = build_on_meta(cfg).to(dtype).eval()
    with FakeTensorMode(allow_non_fake_inputs=True), torch.device("meta"):  # meta parameters join as fakes
        s = cfg.image_size
        args = (
            torch.empty(1, len(cfg.cameras), 6, s, s, dtype=dtype),
            torch.empty(1, len(cfg.depth_views), 3, s, s, dtype=dtype),
            torch.zeros(1, prompt_tokens, dtype=torch.long),
            None,
            torch.empty(1, cfg.heads.state_dim, dtype=dtype),
        )
        tracker = LiveActivations()
        with torch.inference_mode(), tracker:
            model(*args)
    return tracker.peak


def latency_table(cfg: OasisConfig, iterations: int, frame: int) -> None:
    torch.manual_seed(0)
    policy = Policy(OASIS(cfg), cfg, build_byte_tokenizer(), Normalization.identity(), device="cpu")
    policy.warmup(iterations=5)
    print(
        f"tiny model: {cfg.name}, {policy.metadata.params / 1e6:.2f}M params, {cfg.image_size} px input, "
        f"{frame}x{frame} camera frames, {torch.get_num_threads()} threads, {iterations} iterations"
    )
    print(f"{'batch':>5s} {'path':38s} {'p50 ms':>8s} {'p90 ms':>8s} {'per item':>9s} {'x forward':>10s}")
    for batch_size in (1, 4):
        batch = observations(cfg, batch_size, frame)
        with torch.inference_mode():
            tensors, _ = policy.preprocess(batch)

        def bare_forward(tensors: tuple[Any, ...] = tensors) -> None:
            with torch.inference_mode():
                policy.model(*tensors)

        forward, infer = time_interleaved([bare_forward, lambda: policy.infer(batch)], iterations)  # noqa: B023 (timed here)
        base_p50, base_p90 = percentiles(forward)
        p50, p90 = percentiles(infer)
        print(
            f"{batch_size:5d} {'OASIS.forward (baseline)':38s} {base_p50:8.2f} {base_p90:8.2f} "
            f"{base_p50 / batch_size:9.2f} {1.0:10.2f}"
        )
        print(
            f"{batch_size:5d} {'Policy.infer (encode-predict-decode)':38s} {p50:8.2f} {p90:8.2f} "
            f"{p50 / batch_size:9.2f} {p50 / base_p50:10.2f}"
        )


def memory_table(cfg: OasisConfig) -> None:
    rows = param_breakdown(cfg)
    print(format_breakdown(rows))
    params = rows[-1].params
    print(f"\nfull model ({cfg.name}) memory, batch 1, two {cfg.image_size} px views, 56 prompt tokens:")
    print(f"{'dtype':8s} {'weights GiB':>12s} {'activations GiB':>16s} {'total GiB':>10s}")
    for dtype in (torch.float32, torch.bfloat16):
        weights = params * torch.finfo(dtype).bits // 8
        acts = meta_activation_peak(cfg, dtype)
        print(
            f"{str(dtype).removeprefix('torch.'):8s} {weights / 2**30:12.2f} {acts / 2**30:16.3f} "
            f"{(weights + acts) / 2**30:10.2f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch's default)")
    parser.add_argument("--frame", type=int, default=224, help="side of the square camera frames fed to infer")
    parser.add_argument("--tiny", default=str(CONFIGS / "oasis-tiny.yaml"))
    parser.add_argument("--full", default=str(CONFIGS / "oasis-base.yaml"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    latency_table(OasisConfig.from_yaml(args.tiny), args.iterations, args.frame)
    print()
    memory_table(OasisConfig.from_yaml(args.full))


if __name__ == "__main__":
    main()
