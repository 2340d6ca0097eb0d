"""What ``oasis-robot run`` checks and builds before the first tick: the robot config, the server's hello and the
cameras it names, the camera sources and the robot adapter. Every problem an operator can fix is a :class:`CliError`
of one line."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import yaml

from oasis_client import wire
from oasis_client.config_types import yaml_error_line
from oasis_client.connection import AuthenticationError, PolicyClient, ServerError
from oasis_client.robots.base import Robot, RobotConfig

log = logging.getLogger("oasis_client.cli")  # the lines keep the command's logger name

DEFAULT_CONFIG_FILES = {"mock": "mock.yaml", "franka": "franka-fr3.yaml", "kinova": "kinova-gen3.yaml"}
CAMERA_WAIT_S = 5.0


class CliError(Exception):
    """A problem the operator can fix; printed as one line, exit status 2."""


def default_config_path(robot: str) -> Path:
    """``configs/robot/<file>`` from the working directory, else from the source checkout this package is in."""
    relative = Path("configs") / "robot" / DEFAULT_CONFIG_FILES[robot]
    for base in (Path.cwd(), Path(__file__).resolve().parents[2]):
        if (base / relative).is_file():
            return base / relative
    raise CliError(f"no --config given and {relative} is not here; pass --config FILE")


def load_config(robot: str, path: str | None) -> RobotConfig:
    config_path = Path(path) if path is not None else default_config_path(robot)
    if not config_path.is_file():
        raise CliError(f"--config {config_path}: no such file")
    try:
        config = RobotConfig.from_yaml(config_path)
    except (ValueError, TypeError, OSError) as e:
        raise CliError(f"bad robot config: {e}") from None
    except yaml.YAMLError as e:
        raise CliError(f"bad robot config: {yaml_error_line(e)}") from None
    if config.robot != robot:
        raise CliError(f"{config_path} configures robot {config.robot!r}, not --robot {robot}")
    if config.control_hz <= 0:
        raise CliError(f"{config_path}: control_hz must be positive, got {config.control_hz}")
    try:
        check_adapter(config)
    except ValueError as e:
        raise CliError(f"bad robot config: {config_path}: {e}") from None
    return config


def check_adapter(config: RobotConfig) -> None:
    """The adapter block against its robot's settings, here where the file is known, so its mistakes name it."""
    settings: Any
    if config.robot == "mock":
        from oasis_client.sim.robot import MockSettings as settings
    elif config.robot == "franka":
        from oasis_client.robots.franka import FrankaSettings as settings
    else:
        from oasis_client.robots.kinova import KinovaSettings as settings
    settings.from_adapter(config.adapter)


def map_cameras(server: Sequence[str], robot: Sequence[str], overrides: Sequence[str] = ()) -> dict[str, str]:
    """Server camera name -> robot camera name: ``SERVER=ROBOT`` overrides, then equal names, then in order."""
    mapping: dict[str, str] = {}
    for item in overrides:
        server_name, sep, robot_name = item.partition("=")
        if not sep or server_name not in server or robot_name not in robot:
            raise CliError(
                f"--camera-map {item!r}: expected SERVER=ROBOT with SERVER one of {list(server)} "
                f"and ROBOT one of {list(robot)}"
            )
        mapping[server_name] = robot_name
    for name in server:
        if name not in mapping and name in robot and name not in mapping.values():
            mapping[name] = name
    unmatched_server = [name for name in server if name not in mapping]
    unused_robot = [name for name in robot if name not in mapping.values()]
    if len(unused_robot) < len(unmatched_server):
        raise CliError(
            f"the model takes cameras {list(server)} but the robot has {list(robot)}; "
            f"map them with --camera-map SERVER=ROBOT"
        )
    if unmatched_server:
        paired = dict(zip(unmatched_server, unused_robot))
        log.warning(
            "cameras paired by order: %s (choose with --camera-map SERVER=ROBOT)",
            ", ".join(f"model {s} <- robot {r}" for s, r in paired.items()),
        )
        mapping.update(paired)
    return {name: mapping[name] for name in server}


def probe_server(url: str, token: str | None, timeout_s: float) -> wire.ServerHello:
    """Connect once to read the server's hello (and fail fast with a message that says why it cannot)."""
    client = PolicyClient(url, token=token, connect_timeout_s=timeout_s, timeout_s=timeout_s)
    try:
        return client.connect()
    except AuthenticationError as e:
        raise CliError(f"{e} (check --token or OASIS_TOKEN)") from None
    except ServerError as e:
        raise CliError(f"the server at {client.url} refused the session: {e.error.code}: {e.error.message}") from None
    except wire.ProtocolError as e:
        raise CliError(f"the server at {client.url} does not speak this client's protocol: {e}") from None
    except (OSError, TimeoutError, ConnectionError) as e:
        raise CliError(f"cannot reach the server at {client.url}: {type(e).__name__}: {e}") from None
    except Exception as e:  # websockets' handshake errors (wrong path: HTTP 404, not a WebSocket server, ...)
        raise CliError(f"cannot open a session at {client.url}: {type(e).__name__}: {e}") from None
    finally:
        client.close()


def check_hello(hello: wire.ServerHello) -> None:
    if hello.state_dim != 7 or hello.action_dim != 7:
        raise CliError(
            f"the served model has state_dim {hello.state_dim} and action_dim {hello.action_dim}; "
            f"this client drives [x, y, z, rx, ry, rz, gripper] (7 and 7)"
        )
    if hello.chunk_size < 1:
        raise CliError(f"the server announces chunk_size {hello.chunk_size}")


@contextlib.contextmanager
def open_cameras(config: RobotConfig) -> Iterator[dict[str, Any]]:
    """Start an OpenCV source per configured camera and wait for each one's first frame."""
    from oasis_client.cameras import CameraError, OpenCVCamera

    sources: dict[str, Any] = {}
    try:
        try:
            for cam in config.cameras:
                if cam.device is None:
                    raise CliError(f"camera {cam.name!r} has no 'device' in the robot config")
                source = OpenCVCamera(cam.device, cam.width, cam.height, reconnect=cam.reconnect)
                sources[cam.name] = source
                source.start()
                source.wait_for_frame(CAMERA_WAIT_S)
        except (CameraError, TimeoutError, ImportError) as e:
            raise CliError(f"camera: {e}") from None
        yield sources
    finally:
        for source in sources.values():
            source.stop()


def make_robot(config: RobotConfig, seed: int, stack: contextlib.ExitStack) -> Robot:
    if config.robot == "mock":
        from oasis_client.sim.robot import MockRobot

        # The runner advances the sim by the real elapsed time, so the episode runs against real time.
        config.adapter["advance_on_command"] = False
        try:
            return MockRobot(config, seed=seed)
        except ValueError as e:
            raise CliError(f"bad mock robot config: {e}") from None
    cameras = stack.enter_context(open_cameras(config))
    try:
        if config.robot == "franka":
            from oasis_client.robots.franka import FrankaRobot

            return FrankaRobot(config, cameras=cameras)
        from oasis_client.robots.kinova import KinovaRobot

        return KinovaRobot(config, cameras=cameras)
    except ValueError as e:
        raise CliError(f"bad {config.robot} config: {e}") from None


def check_mock_instruction(instruction: str | None) -> None:
    """The mock can only judge its own tasks: an instruction must be one of them (or a family name)."""
    if instruction is None:
        return
    from oasis_client.sim.scene import FAMILIES, MockTask

    if instruction in FAMILIES:
        return
    try:
        MockTask.from_instruction(instruction)
    except ValueError as e:
        raise CliError(f"--instruction for the mock: {e}; or a family name {list(FAMILIES)}; or omit it") from None


# --- oasis-robot run --------------------------------------------------------------------------------------
