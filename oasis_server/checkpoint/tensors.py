"""A model's tensors: empty (meta) builds, tied weights stored once, strict checks, loading by assignment."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING

import torch
from torch import nn

from oasis_server.checkpoint.errors import CheckpointError
from oasis_server.checkpoint.header import _FLOAT_DTYPES, TensorInfo
from oasis_server.model.config import OasisConfig

if TYPE_CHECKING:
    from oasis_server.model.oasis import OASIS


@contextlib.contextmanager
def _parameters_on_meta() -> Iterator[None]:
    """Build modules with parameters on the meta device but buffers real.

    Loading with ``assign=True`` then replaces every parameter without a second copy in memory, while
    non-persistent buffers (RoPE frequencies), which no checkpoint holds, keep their computed values.
    Initialisers run on meta parameters as no-ops, so big models build in moments. The patch is
    process-wide while it lasts: no other thread should construct modules meanwhile.
    """
    original = nn.Module.register_parameter

    def register_on_meta(module: nn.Module, name: str, param: nn.Parameter | None) -> None:
        original(module, name, param)
        if param is not None and param.device.type != "meta":
            module._parameters[name] = nn.Parameter(param.to("meta"), requires_grad=param.requires_grad)

    nn.Module.register_parameter = register_on_meta  # type: ignore[method-assign]
    try:
        yield
    finally:
        nn.Module.register_parameter = original  # type: ignore[method-assign]


def _model_class() -> type[OASIS]:
    # Imported on first use: the model stack (timm, transformers) costs seconds that inspect never needs.
    from oasis_server.model.oasis import OASIS

    return OASIS


def build_empty_model(config: OasisConfig) -> OASIS:
    """OASIS with meta parameters (no memory, no init cost): a shape template and a target for loading."""
    with _parameters_on_meta():
        return _model_class()(config)


def tied_aliases(model: nn.Module) -> dict[str, str]:
    """State-dict names that share a tensor with an earlier name: ``{alias: canonical}``."""
    keys = set(model.state_dict(keep_vars=True))
    first_name: dict[int, str] = {}
    aliases: dict[str, str] = {}
    named = list(model.named_parameters(remove_duplicate=False)) + list(model.named_buffers(remove_duplicate=False))
    for name, tensor in named:
        if name not in keys:
            continue  # a non-persistent buffer
        canonical = first_name.setdefault(id(tensor), name)
        if canonical != name:
            aliases[name] = canonical
    return aliases


def storable_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict safetensors accepts: tied tensors once (under their first name), contiguous, on CPU."""
    aliases = tied_aliases(model)
    return {
        name: tensor.detach().to("cpu").contiguous()
        for name, tensor in model.state_dict().items()
        if name not in aliases
    }


def _expected_tensors(model: nn.Module) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    aliases = tied_aliases(model)
    return {
        name: (tuple(tensor.shape), tensor.dtype)
        for name, tensor in model.state_dict(keep_vars=True).items()
        if name not in aliases
    }


def _few(names: list[str], limit: int = 5) -> str:
    shown = ", ".join(sorted(names)[:limit])
    return shown + (f", ... ({len(names) - limit} more)" if len(names) > limit else "")


def check_tensors(
    found: Mapping[str, TensorInfo], model: nn.Module, where: str, *, expected_by: str = "the config"
) -> None:
    """Fail unless ``found`` has exactly the model's tensors with its shapes (and a compatible dtype kind)."""
    expected = _expected_tensors(model)
    missing = [n for n in expected if n not in found]
    unexpected = [n for n in found if n not in expected]
    if missing:
        raise CheckpointError(
            f"{where} is missing {len(missing)} of the {len(expected)} tensors {expected_by} expects: {_few(missing)}"
        )
    if unexpected:
        raise CheckpointError(
            f"{where} has {len(unexpected)} unexpected tensors that {expected_by} does not define: {_few(unexpected)}"
        )
    misshaped = [n for n, (shape, _) in expected.items() if found[n].shape != shape]
    if misshaped:
        first = misshaped[0]
        raise CheckpointError(
            f"{where}: the weights disagree with {expected_by}: tensor {first!r} has shape "
            f"{list(found[first].shape)} in the file, {expected_by} expects {list(expected[first][0])}"
            + (f" ({len(misshaped) - 1} more mis-shaped: {_few(misshaped[1:])})" if len(misshaped) > 1 else "")
        )
    for name, (_, dtype) in expected.items():
        if dtype.is_floating_point != (found[name].dtype in _FLOAT_DTYPES):
            raise CheckpointError(f"{where}: tensor {name!r} is {found[name].dtype}, expected like {dtype}")


def assign_weights(model: nn.Module, tensors: dict[str, torch.Tensor]) -> None:
    """Load ``tensors`` (tied names stored once) strictly by assignment, then restore the ties."""
    aliases = tied_aliases(model)
    full = dict(tensors)
    for alias, canonical in aliases.items():
        full[alias] = tensors[canonical]
    model.load_state_dict(full, strict=True, assign=True)
    for alias, canonical in aliases.items():
        owner_path, _, leaf = alias.rpartition(".")
        source_path, _, source_leaf = canonical.rpartition(".")
        shared = getattr(model.get_submodule(source_path), source_leaf)
        setattr(model.get_submodule(owner_path), leaf, shared)
    left_on_meta = [n for n, t in [*model.named_parameters(), *model.named_buffers()] if t.device.type == "meta"]
    if left_on_meta:
        raise CheckpointError(f"tensors left without values after loading: {_few(left_on_meta)}")


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
