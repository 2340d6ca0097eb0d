"""``oasis-robot run --robot franka`` against franky-sim under a pseudo-terminal, as an operator runs a real-robot
evaluation: the keys label the episodes and send the arm home, Enter starts the next one, every tick is recorded
and the session is reported. The cameras are real OpenCV sources: raw video streamed at 30 fps through FIFOs, as
a capture device delivers it (a file would be read as fast as it decodes)."""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from test_franka import CONFIG_PATH, sim  # noqa: F401  (sim: this module's own franky-sim)
from test_operator import PtyCli
from test_robot_cli import address

from oasis_client.session_report import wilson_interval

FPS = 30.0


class FifoCamera:
    """Raw video (YUV4MPEG2) written into a FIFO at ``FPS`` until :meth:`stop`, for OpenCV to read as a camera;
    the picture changes slowly from frame to frame."""

    def __init__(self, path: Path, width: int, height: int, level: int) -> None:
        self.path, self.width, self.height, self.level = path, width, height, level
        os.mkfifo(path)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"fifo-{path.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            with open(self.path, "wb") as out:  # waits for the reader: the client opening its camera
                out.write(f"YUV4MPEG2 W{self.width} H{self.height} F30:1 Ip A1:1 C444\n".encode())
                chroma = bytes([128]) * (2 * self.width * self.height)
                due, frame = time.monotonic(), 0
                while not self._stop.is_set():
                    luma = bytes([(self.level + frame) % 200 + 20]) * (self.width * self.height)
                    out.write(b"FRAME\n" + luma + chroma)
                    out.flush()
                    frame += 1
                    due += 1 / FPS
                    self._stop.wait(max(0.0, due - time.monotonic()))  # a camera's pace, not synchronisation
        except (BrokenPipeError, OSError):
            return  # the client closed its camera

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():  # a writer still waiting for a reader that never came: be that reader
            fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK)
            self._thread.join(5)
            os.close(fd)


@pytest.fixture(scope="module")
def server(served: Any, tiny_checkpoint: Path) -> Iterator[Any]:
    with served(tiny_checkpoint, "--rate-hz", "10") as running:
        yield running


def franka_config(tmp_path: Path, host: str) -> tuple[Path, list[FifoCamera]]:
    """The committed FR3 config pointed at the sim, its cameras FIFOs."""
    data = yaml.safe_load(CONFIG_PATH.read_text())
    data["adapter"].update(host=host, sim=True, gripper_speed_m_s=0.1, connect_timeout_s=15.0)
    cameras = []
    for level, camera in enumerate(data["cameras"]):
        camera["device"] = str(tmp_path / f"{camera['name']}.y4m")
        cameras.append(FifoCamera(Path(camera["device"]), camera["width"], camera["height"], 60 * level))
    path = tmp_path / "franka-sim.yaml"
    path.write_text(yaml.safe_dump(data))
    return path, cameras


def test_a_recorded_franka_session_on_franky_sim_driven_by_the_keys(sim: Any, server: Any, tmp_path: Path) -> None:  # noqa: F811
    config, cameras = franka_config(tmp_path, sim.host)
    record = tmp_path / "session"
    args = ["--robot", "franka", "--config", str(config), "--instruction", "put the red block in the bowl"]
    maps = ["--camera-map", "third_person=cam_high", "wrist=cam_wrist"]
    cli = PtyCli("run", "--server", address(server), *args, *maps, "--episodes", "3", "--record", str(record))
    try:
        mark = cli.wait_for(r"ep 1/3 step \d+ \| run", timeout_s=120).end()
        mark = cli.press("s")
        first = cli.wait_for(r"episode 1/3: success=yes stopped=operator success .*", mark).group(0)
        mark = cli.wait_for(r"episode 2/3: reset the scene, then press Enter", mark).end()
        mark = cli.press("\r")
        mark = cli.wait_for(r"ep 2/3 step \d+", mark).end()
        mark = cli.press("r")
        mark = cli.wait_for(r"episode 2/3: discarded \(retry\)", mark).end()
        mark = cli.wait_for(r"episode 2/3: reset the scene, then press Enter", mark).end()
        mark = cli.press("\r")
        mark = cli.wait_for(r"ep 2/3 step \d+", mark).end()
        mark = cli.press("iput the blue block in the bowl\r")
        cli.wait_for(r"new instruction 'put the blue block in the bowl'", mark)
        mark = cli.press("h")
        cli.wait_for(r"operator: going home", mark)
        mark = cli.wait_for(r"operator: at home: the arm holds", mark, timeout_s=60).end()
        mark = cli.press("f")
        second = cli.wait_for(r"episode 2/3: success=no stopped=operator failure .*", mark).group(0)
        mark = cli.wait_for(r"episode 3/3: reset the scene, then press Enter", mark).end()
        cli.press("q")
        assert cli.proc.wait(timeout=60) == 0, cli.text
    finally:
        cli.close()
        for camera in cameras:
            camera.stop()
    assert "robot disconnected" in cli.text

    info = json.loads((record / "meta/info.json").read_text())
    assert (info["robot_type"], info["fps"], info["total_episodes"]) == ("franka", 20, 2)
    assert info["features"]["observation.images.cam_high"]["shape"] == [224, 224, 3]
    episodes = pq.read_table(record / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["success"], e["stopped"]) for e in episodes] == [(True, "operator success"), (False, "operator failure")]
    assert episodes[1]["tasks"] == ["put the red block in the bowl", "put the blue block in the bowl"]
    assert [e["length"] for e in episodes] == [int(line.split(" steps=")[1].split()[0]) for line in (first, second)]
    data = pq.read_table(record / "data/chunk-000/file-000.parquet").to_pydict()
    states = np.asarray(data["observation.state"])
    low, high = (
        np.asarray(info["oasis"]["recording"]["robot_config"]["safety"]["workspace_min"]),
        np.asarray(info["oasis"]["recording"]["robot_config"]["safety"]["workspace_max"]),
    )
    assert np.all(states[:, :3] >= low - 0.01) and np.all(states[:, :3] <= high + 0.01)  # the arm stayed inside
    second_ticks = [i for i, e in enumerate(data["episode_index"]) if e == 1]
    homing = [i for i in second_ticks if data["rollout.commanded"][i] and data["rollout.chunk_seq"][i] == -1]
    assert homing and "operator: paused at home" in {data["rollout.hold_reason"][i] for i in second_ticks}
    home = np.asarray(yaml.safe_load(CONFIG_PATH.read_text())["home"][:3])
    assert np.linalg.norm(states[second_ticks[-1], :3] - home) < 0.003  # recorded where the arm came to rest
    assert any(data["rollout.commanded"][i] and data["rollout.chunk_seq"][i] >= 0 for i in range(len(states)))

    report = json.loads((record / "report.json").read_text())
    assert report["success"][-1]["interval"] == pytest.approx(list(wilson_interval(1, 2)))
    assert [row["instruction"] for row in report["success"]] == [
        "put the red block in the bowl", "put the blue block in the bowl", "all"
    ]  # fmt: skip
    assert report["tick_jitter_ms"]["count"] == len(states) - 2 and (record / "report.html").exists()
