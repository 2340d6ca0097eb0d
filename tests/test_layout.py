"""The dependency direction of docs/architecture.md, read from the source: what the server may take from the client,
that the client never reaches into the server, and that no two modules import each other at load time."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {"oasis_server": REPO / "oasis_server", "oasis_client": REPO / "client" / "oasis_client"}
# What the server may import from the client: its wire protocol, SE(3), the Rerun conventions and the wording of a
# config mistake both halves share, and (for training and evaluation) the simulator.
SERVER_MAY_USE = (
    "oasis_client.wire",
    "oasis_client.codec",
    "oasis_client.se3",
    "oasis_client.viz",
    "oasis_client.config_types",
    "oasis_client.sim",
)


def modules(package: str) -> dict[str, Path]:
    root = PACKAGES[package]
    found = {}
    for path in sorted(root.rglob("*.py")):
        parts = [package, *path.relative_to(root).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts.pop()
        found[".".join(parts)] = path
    return found


ALL = {**modules("oasis_server"), **modules("oasis_client")}


def imports(path: Path, *, top_level_only: bool) -> set[str]:
    """Modules ``path`` imports (``from a import b`` counts ``a.b`` where that is a module of ours)."""
    tree = ast.parse(path.read_text(), str(path))
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names if f"{node.module}.{alias.name}" in ALL)
    return found


def test_the_server_takes_from_the_client_only_the_protocol_se3_rerun_and_the_simulator() -> None:
    wrong = {
        f"{name}: {used}"
        for name, path in modules("oasis_server").items()
        for used in imports(path, top_level_only=False)
        if used.split(".")[0] == "oasis_client" and used != "oasis_client" and not used.startswith(SERVER_MAY_USE)
    }
    assert not wrong, sorted(wrong)


def test_the_client_never_imports_the_server_or_torch() -> None:
    wrong = {
        f"{name}: {used}"
        for name, path in modules("oasis_client").items()
        for used in imports(path, top_level_only=False)
        if used.split(".")[0] in ("oasis_server", "torch", "transformers", "timm", "pydantic")
    }
    assert not wrong, sorted(wrong)


@pytest.mark.parametrize(
    ("part", "never"),
    [
        ("oasis_server.server", ("oasis_server.train",)),
        ("oasis_server.train", ("oasis_server.server",)),
        ("oasis_server.checkpoint", ("oasis_server.policy", "oasis_server.server", "oasis_server.train")),
        (
            "oasis_server.model",
            ("oasis_server.policy", "oasis_server.server", "oasis_server.train", "oasis_server.checkpoint"),
        ),
    ],
)
def test_inside_the_server_each_part_imports_only_what_is_below_it(part: str, never: tuple[str, ...]) -> None:
    wrong = {
        f"{name}: {used}"
        for name, path in modules("oasis_server").items()
        if name == part or name.startswith(part + ".")
        for used in imports(path, top_level_only=False)
        if used.startswith(never)
    }
    assert not wrong, sorted(wrong)


def test_no_two_modules_import_each_other_at_load_time() -> None:
    graph = {
        name: {used for used in imports(path, top_level_only=True) if used in ALL and used != name}
        for name, path in ALL.items()
    }
    # A package's __init__ is loaded with any of its modules, but none of ours imports its own modules.
    cycles = []

    def visit(node: str, trail: list[str], done: set[str]) -> None:
        if node in trail:
            cycles.append(trail[trail.index(node) :] + [node])
            return
        if node in done:
            return
        for nxt in sorted(graph[node]):
            visit(nxt, [*trail, node], done)
        done.add(node)

    done: set[str] = set()
    for name in sorted(graph):
        visit(name, [], done)
    assert not cycles, cycles[:3]


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_the_layout_this_test_reads_is_the_one_on_disk(package: str) -> None:
    # Guards the three tests above against reading nothing (a moved package would make them pass vacuously).
    assert len(modules(package)) > 20
