"""The served path on CUDA: ``Policy.infer`` for oasis-base (random weights, bf16), eager against each compile mode.

What ``oasis-serve`` runs, end to end: camera frames of ``--camera`` size (uint8, resized on the device), the
prompt tokenised and padded to its bucket, one forward, one copy of the outputs to the host, un-normalised actions
and absolute targets. For each mode of ``--modes`` (``off`` = eager, the baseline of this run) and each batch of
``--batches``: p50 / p99 ms over ``--iterations`` calls, the preprocess and forward shares, the peak GPU memory
(allocated and reserved by torch's allocator) and, compiled, the warm-up (compile) time and the largest gap of the
actions from eager's on the same frames (bf16 rounding, padding under the attention mask). Then the depth model on
one view against both (``--depth-views``), eager. Without CUDA it prints "needs CUDA" and exits 0, unless
``--device cpu`` asks for a run on the CPU (the tiny config's, to check the script itself: no memory figures). Not a
test: it prints figures and never gates on them. Rows print as they finish, so a time cap still leaves the rows
before it.

    python benchmarks/model_gpu.py [--modes off,default,reduce-overhead] [--batches 1,2,4,8] [--iterations 50]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from oasis_server.checkpoint.normalization import Normalization
from oasis_server.model.config import OasisConfig
from oasis_server.model.oasis import OASIS
from oasis_server.policy import Observation, Policy
from oasis_server.tokenizer import build_byte_tokenizer

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "model"
INSTRUCTION = "put the black bowl on the plate"


def observations(cfg: OasisConfig, count: int, camera: tuple[int, int], seed: int = 0) -> list[Observation]:
    """``count`` different frames: random camera images of ``camera`` (H, W) and states near a Franka's home."""
    rng = np.random.default_rng(seed)
    return [
        Observation(
            images={c: rng.integers(0, 256, (*camera, 3), dtype=np.uint8) for c in cfg.cameras},
            state=np.array([0.45, 0.0, 0.3, 3.1, 0.0, 0.0, 0.0], np.float32)
            + rng.normal(0, 0.01, 7).astype(np.float32),
            instruction=INSTRUCTION,
        )
        for _ in range(count)
    ]


def served_policy(
    model: OASIS, cfg: OasisConfig, device: str, mode: str, max_batch: int, bucket: int, drop: bool
) -> Policy:
    return Policy(
        model,
        cfg,
        build_byte_tokenizer(),
        Normalization.identity(),
        device=device,
        dtype="bfloat16" if device == "cuda" else "float32",
        compile_mode=None if mode == "off" else mode,
        max_batch=max_batch,
        prompt_buckets=(bucket,),
        drop_unused=drop,
    )


def time_infer(policy: Policy, batch: list[Observation], iterations: int) -> dict[str, float]:
    """p50 / p99 of ``policy.infer(batch)`` (it returns host arrays: each call is synchronised) and its parts."""
    cuda = policy.device.type == "cuda"
    for _ in range(3):
        policy.infer(batch)
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    total, pre, model = [], [], []
    for _ in range(iterations):
        start = time.perf_counter()
        out = policy.infer(batch)
        total.append((time.perf_counter() - start) * 1e3)
        pre.append(out[0].preprocess_ms)
        model.append(out[0].model_ms)
    return {
        "p50": float(np.percentile(total, 50)),
        "p99": float(np.percentile(total, 99)),
        "pre": float(np.median(pre)),
        "model": float(np.median(model)),
        "peak": torch.cuda.max_memory_allocated() / 2**30 if cuda else float("nan"),
        "reserved": torch.cuda.max_memory_reserved() / 2**30 if cuda else float("nan"),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(CONFIGS / "oasis-base.yaml"))
    parser.add_argument("--modes", default="off,default,reduce-overhead", help="comma list of --compile modes")
    parser.add_argument("--batches", default="1,2,4,8", help="comma list of batch sizes (default 1,2,4,8)")
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--camera", default="480x640", help="camera frame HxW, resized on the device (default 480x640)")
    parser.add_argument("--prompt-bucket", type=int, default=32, help="the one prompt bucket warmed up (default 32)")
    parser.add_argument("--depth-views", default="all,first", help="first: also DA3 on the first camera only")
    parser.add_argument("--device", choices=["cuda", "cpu"], default="cuda", help="cpu: check the script (tiny)")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        print("needs CUDA: no CUDA device is visible, nothing measured")
        return 0
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    batches = sorted(int(b) for b in args.batches.split(","))
    camera = tuple(int(x) for x in args.camera.lower().split("x"))
    assert len(camera) == 2, "--camera is HxW"

    cfg = OasisConfig.from_yaml(args.config)
    torch.manual_seed(0)
    model = OASIS(cfg)  # on the host, as a checkpoint loads; the Policy moves what the forward runs to the device
    frames = observations(cfg, max(batches), camera)
    device_name, dtype = (torch.cuda.get_device_name(), "bf16") if args.device == "cuda" else ("CPU", "fp32")
    print(
        f"{device_name} | torch {torch.__version__} | {cfg.name} "
        f"{sum(p.numel() for p in model.parameters()) / 1e9:.3f}B params, {dtype} | cameras {len(cfg.cameras)} x "
        f"{camera[0]}x{camera[1]} -> {cfg.image_size} | {args.iterations} iterations a row",
        flush=True,
    )
    header = (
        f"{'mode':16s} {'batch':>5s} {'p50 ms':>7s} {'p99 ms':>7s} {'x eager':>7s} {'pre ms':>6s} {'fwd ms':>6s} "
        f"{'peak GiB':>8s} {'rsvd GiB':>8s} {'warm-up s':>9s} {'max|da|':>8s}"
    )
    print(header, flush=True)
    eager: dict[int, tuple[float, np.ndarray]] = {}  # batch -> (p50, actions)
    prompt_tokens = 0
    for mode in modes:
        policy = served_policy(model, cfg, args.device, mode, max(batches), args.prompt_bucket, drop=not prompt_tokens)
        if not prompt_tokens:
            prompt_tokens = len(policy.prompt(INSTRUCTION))
            dropped = sum(policy.dropped.values())
            weights = sum(p.numel() * p.element_size() for p in policy.model.parameters()) / 2**30
            print(f"(weights on the device {weights:.2f} GiB; {dropped / 1e6:.1f}M parameters left on the host)")
        start = time.perf_counter()
        policy.warmup(iterations=2)
        warm_s = time.perf_counter() - start
        for b in batches:
            row = time_infer(policy, frames[:b], args.iterations)
            actions = np.stack([o.actions for o in policy.infer(frames[:b])])
            if mode == "off":
                eager[b] = (row["p50"], actions)
            base = eager.get(b)
            ratio = f"{row['p50'] / base[0]:7.2f}" if base else f"{'-':>7s}"
            gap = f"{np.abs(actions - base[1]).max():8.4f}" if base and mode != "off" else f"{'-':>8s}"
            print(
                f"{mode:16s} {b:5d} {row['p50']:7.2f} {row['p99']:7.2f} {ratio} {row['pre']:6.2f} {row['model']:6.2f} "
                f"{row['peak']:8.2f} {row['reserved']:8.2f} {warm_s:9.1f} {gap}",
                flush=True,
            )
        del policy
        if args.device == "cuda":
            torch.cuda.empty_cache()

    views = [v.strip() for v in args.depth_views.split(",") if v.strip()]
    if "first" in views and len(cfg.depth_views) > 1:
        data = cfg.to_dict()
        one = OasisConfig.from_dict({**data, "depth": {**data["depth"], "views": [cfg.depth_views[0]]}})
        model.config = one  # the same weights: which views DA3 sees changes no parameter's shape
        policy = served_policy(model, one, args.device, "off", max(batches), args.prompt_bucket, drop=False)
        policy.warmup(iterations=2)
        for b in (batches[0], batches[-1]):
            row = time_infer(policy, frames[:b], args.iterations)
            base = eager.get(b)
            ratio = f"{row['p50'] / base[0]:7.2f}" if base else f"{'-':>7s}"
            label = "off, DA3 1 view"
            print(
                f"{label:16s} {b:5d} {row['p50']:7.2f} {row['p99']:7.2f} {ratio} {row['pre']:6.2f} "
                f"{row['model']:6.2f} {row['peak']:8.2f} {row['reserved']:8.2f} {'-':>9s} {'-':>8s}",
                flush=True,
            )
    print("(x eager: p50 against mode off at the same batch; max|da|: the largest action gap from eager's)")
    print(f"(the byte-level test tokenizer: {prompt_tokens} prompt tokens, not Qwen's ~56)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
