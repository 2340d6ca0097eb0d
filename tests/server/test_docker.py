"""The container files, without docker: torch's pins live in one file that make venv and the server image both
install, the image's base adds no CUDA of its own, and its entrypoint and healthcheck follow OASIS_PORT (both
run here, as the image would run them, against a real oasis-serve on loopback)."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
from importlib.metadata import version
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
SERVER = REPO / "docker" / "server.Dockerfile"
TORCH_PINS = REPO / "requirements-torch.txt"
STARTUP_TIMEOUT_S = 120.0  # importing torch on a busy 2-core machine is slow


def instructions(dockerfile: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, continuation lines joined and comments dropped."""
    text = re.sub(r"\\\n", " ", dockerfile.read_text())
    lines = [line.strip() for line in text.splitlines()]
    return [
        (line.split(None, 1)[0].upper(), line.split(None, 1)[1] if " " in line else "")
        for line in lines
        if line and not line.startswith("#")
    ]


def arg_default(dockerfile: Path, name: str) -> str:
    for instruction, rest in instructions(dockerfile):
        if instruction == "ARG" and rest.startswith(f"{name}="):
            return shlex.split(rest.removeprefix(f"{name}="))[0]
    raise AssertionError(f"{dockerfile.name} has no ARG {name}=...")


def exec_form(dockerfile: Path, instruction: str) -> list[str]:
    """The JSON array of the last ``instruction`` (HEALTHCHECK: of its CMD)."""
    rest = [r for i, r in instructions(dockerfile) if i == instruction][-1]
    return json.loads(rest[rest.index("[") :])


def pip_installs(dockerfile: Path) -> list[str]:
    return [rest for instruction, rest in instructions(dockerfile) if instruction == "RUN" and "pip install" in rest]


def test_torch_is_pinned_in_one_file_that_make_venv_and_the_server_image_install() -> None:
    pins = [line for line in TORCH_PINS.read_text().splitlines() if line and not line.startswith("#")]
    assert sorted(pin.split("==")[0] for pin in pins) == ["torch", "torchvision"], pins
    assert all(re.fullmatch(r"[a-z]+==[\d.]+", pin) for pin in pins), pins
    makefile = (REPO / "Makefile").read_text()
    assert "-r requirements-torch.txt" in makefile
    for text in (makefile, SERVER.read_text()):
        assert not re.search(r"torch(vision)?\s*[=<>~]=", text), "a second copy of the pins"
    assert any("requirements-torch.txt" in rest.split()[:-1] for i, rest in instructions(SERVER) if i == "COPY")
    first, *rest = pip_installs(SERVER)
    assert "-r requirements-torch.txt" in first
    assert all("-c requirements-torch.txt" in run for run in rest), "nothing may move torch off its pins"
    # The venv these tests run in is the one make venv built from the same file (a +cuXXX build included).
    installed = {name: version(name).split("+")[0] for name in ("torch", "torchvision")}
    assert installed == dict(pin.split("==") for pin in pins)


def test_server_image_has_no_cuda_base_and_asks_the_driver_for_torchs_cuda() -> None:
    base = arg_default(SERVER, "PYTHON_IMAGE")
    assert base.startswith("python:3.") and "cuda" not in base
    assert [rest for i, rest in instructions(SERVER) if i == "FROM"] == ["${PYTHON_IMAGE}"]
    env = " ".join(rest for i, rest in instructions(SERVER) if i == "ENV").split()
    assert "NVIDIA_DRIVER_CAPABILITIES=compute,utility" in env  # the toolkit's default (utility) has no CUDA
    assert "NVIDIA_REQUIRE_CUDA=${NVIDIA_REQUIRE_CUDA}" in env
    required = re.fullmatch(r"cuda>=(\d+)\.0", arg_default(SERVER, "NVIDIA_REQUIRE_CUDA"))
    assert required is not None
    import torch

    if torch.version.cuda is not None:  # PyPI's default build, as the image installs it (not a CPU-only torch)
        assert torch.version.cuda.split(".")[0] == required.group(1)


def test_server_image_follows_oasis_port() -> None:
    assert arg_default(SERVER, "OASIS_PORT") == "8000"
    assert ("EXPOSE", "${OASIS_PORT}") in instructions(SERVER)
    assert "OASIS_PORT" in " ".join(exec_form(SERVER, "HEALTHCHECK"))
    assert "8000" not in " ".join(exec_form(SERVER, "HEALTHCHECK") + exec_form(SERVER, "ENTRYPOINT"))
    assert "--port" not in exec_form(SERVER, "CMD")  # the entrypoint passes OASIS_PORT
    compose = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())["services"]["oasis-serve"]
    assert compose["environment"]["OASIS_PORT"] == "${OASIS_PORT:-8000}"
    assert compose["ports"] == ["${OASIS_PORT:-8000}:${OASIS_PORT:-8000}"]


def test_dockerignore_leaves_out_local_outputs() -> None:
    ignored = (REPO / ".dockerignore").read_text().split()
    assert {".venv*", ".git", "out", ".demo", "*.rrd"} <= set(ignored)


def test_the_entrypoint_serves_on_oasis_port_and_the_healthcheck_sees_it_ready(tiny_checkpoint: Path) -> None:
    with socket.create_server(("127.0.0.1", 0)) as probe:
        port = probe.getsockname()[1]
    venv_bin = str(Path(sys.executable).parent)  # oasis-serve and python3, where the image has them on PATH
    env = {**os.environ, "PATH": f"{venv_bin}:{os.environ['PATH']}", "OASIS_PORT": str(port), "OMP_NUM_THREADS": "1"}
    env.pop("OASIS_TOKEN", None)
    healthcheck = exec_form(SERVER, "HEALTHCHECK")
    assert subprocess.run(healthcheck, env=env, capture_output=True, timeout=30).returncode != 0  # nothing there yet
    # The image's ENTRYPOINT as it stands; the arguments stand in for its CMD (a local checkpoint, loopback, CPU).
    command = [*exec_form(SERVER, "ENTRYPOINT"), "--ckpt", str(tiny_checkpoint), "--host", "127.0.0.1"]
    proc = subprocess.Popen(
        command,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    lines: list[str] = []
    ready = threading.Event()

    def watch() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if "ready at ws://" in line:
                ready.set()
        ready.set()  # exited: the assertions below say how

    threading.Thread(target=watch, daemon=True).start()
    try:
        ready.wait(STARTUP_TIMEOUT_S)
        assert any(f"ready at ws://127.0.0.1:{port}/" in line for line in lines), "".join(lines)
        # exec: the shell has become oasis-serve's python (same pid), so docker stop's signal reaches the server
        assert Path(f"/proc/{proc.pid}/exe").resolve().name.startswith("python")
        health = subprocess.run(healthcheck, env=env, capture_output=True, timeout=30)
        assert health.returncode == 0, health.stderr.decode()
    finally:
        proc.terminate()
        try:
            status = proc.wait(30)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)  # whatever outlived the entrypoint's process (none with exec)
    assert status == 0, "".join(lines)  # SIGTERM drains and exits 0
