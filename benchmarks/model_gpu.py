"""Model latency on CUDA: oasis-base (random weights, bf16) eager vs torch.compile, batch 1.

The eager forward is the baseline measured in the same run; each compile mode is reported as a ratio to it
(p50 / p99 over `--iterations` synchronised steps, outputs copied to the host as the Policy does), with its
compile time and peak GPU memory (`torch.cuda.max_memory_allocated`). The end-to-end `Policy.infer` (resize,
normalise, tokenise, forward, postprocess) closes the table. Without CUDA it prints "needs CUDA" and exits 0.
Not a test: it prints figures and never gates on them.

    python benchmarks/model_gpu.py [--modes eager,max-autotune] [--iterations 100] [--prompt-tokens 56]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from oasis_server.checkpoint.normalization import Normalization
from oasis_server.model.config import OasisConfig
from oasis_server.model.oasis import OASIS
from oasis_server.policy import Observation, Policy
from oasis_server.tokenizer import build_byte_tokenizer

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "model"


def timed_steps(step: Callable[[], Any], iterations: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        step()
    torch.cuda.synchronize()
    samples = []
    for _ in range(iterations):
        start = time.perf_counter()
        step()
        torch.cuda.synchronize()
        samples.append((time.perf_counter() - start) * 1e3)
    return samples


def model_inputs(cfg: OasisConfig, batch: int, prompt_tokens: int, dtype: torch.dtype) -> tuple[Any, ...]:
    """Normalised-looking random tensors at the model's input shapes (a typical prompt is ~56 Qwen tokens)."""
    g = torch.Generator(device="cuda").manual_seed(0)
    s = cfg.image_size
    return (
        torch.randn(batch, len(cfg.cameras), 6, s, s, device="cuda", generator=g).to(dtype),
        torch.randn(batch, len(cfg.depth_views), 3, s, s, device="cuda", generator=g).to(dtype),
        torch.randint(0, cfg.llm.vocab_size, (batch, prompt_tokens), device="cuda", generator=g),
        None,
        (torch.rand(batch, cfg.heads.state_dim, device="cuda", generator=g) * 2 - 1).to(dtype),
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(CONFIGS / "oasis-base.yaml"))
    parser.add_argument(
        "--modes",
        default="eager,max-autotune",
        help="comma list: eager and torch.compile modes (reduce-overhead, max-autotune, ...)",
    )
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--prompt-tokens", type=int, default=56)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        print("needs CUDA: no CUDA device is visible, nothing measured")
        return 0

    cfg = OasisConfig.from_yaml(args.config)
    torch.manual_seed(0)
    with torch.device("cuda"):
        model = OASIS(cfg)
    policy = Policy(model, cfg, build_byte_tokenizer(), Normalization.identity(), device="cuda", dtype="bfloat16")
    weights_gib = torch.cuda.memory_allocated() / 2**30
    inputs = model_inputs(cfg, args.batch, args.prompt_tokens, policy.dtype)
    print(
        f"{torch.cuda.get_device_name()} | torch {torch.__version__} | {cfg.name} "
        f"{policy.metadata.params / 1e9:.3f}B params, bf16 weights {weights_gib:.2f} GiB | batch {args.batch}, "
        f"{args.prompt_tokens} prompt tokens, {args.iterations} iterations"
    )
    print(f"{'path':34s} {'compile s':>9s} {'p50 ms':>8s} {'p99 ms':>8s} {'x eager':>8s} {'peak GiB':>9s}")

    eager_p50 = None
    for mode in [m.strip() for m in args.modes.split(",") if m.strip()]:
        forward = model if mode == "eager" else torch.compile(model, mode=mode)

        def step(forward: Callable[..., Any] = forward) -> None:
            torch.compiler.cudagraph_mark_step_begin()  # CUDA-graph outputs of the last step may be reused
            out = forward(*inputs)
            out.actions.float().cpu()
            out.trajectory.float().cpu()

        torch.cuda.reset_peak_memory_stats()
        with torch.inference_mode():
            start = time.perf_counter()
            step()
            torch.cuda.synchronize()
            first_s = time.perf_counter() - start
            samples = timed_steps(step, args.iterations, args.warmup)
        p50, p99 = np.percentile(samples, 50), np.percentile(samples, 99)
        eager_p50 = p50 if mode == "eager" else eager_p50
        ratio = f"{p50 / eager_p50:8.2f}" if eager_p50 else f"{'-':>8s}"
        compile_s = f"{first_s:9.1f}" if mode != "eager" else f"{'-':>9s}"
        peak = torch.cuda.max_memory_allocated() / 2**30
        label = "OASIS.forward eager" if mode == "eager" else f"OASIS.forward compile {mode}"
        print(f"{label:34s} {compile_s} {p50:8.2f} {p99:8.2f} {ratio} {peak:9.2f}")

    rng = np.random.default_rng(0)
    obs = Observation(
        images={c: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for c in cfg.cameras},
        state=np.array([0.45, 0.0, 0.3, 3.1, 0.0, 0.0, 0.0], np.float32),
        instruction="put the black bowl on the plate",
    )
    torch.cuda.reset_peak_memory_stats()
    samples = timed_steps(lambda: policy.infer([obs]), args.iterations, args.warmup)
    p50, p99 = np.percentile(samples, 50), np.percentile(samples, 99)
    ratio = f"{p50 / eager_p50:8.2f}" if eager_p50 else f"{'-':>8s}"
    tokens = len(policy.prompt(obs.instruction))
    print(
        f"{'Policy.infer eager':34s} {'-':>9s} {p50:8.2f} {p99:8.2f} {ratio} "
        f"{torch.cuda.max_memory_allocated() / 2**30:9.2f}"
    )
    print(f"(Policy.infer uses the byte-level test tokenizer: {tokens} prompt tokens, not Qwen's ~56)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
