"""The real ``oasis-ckpt`` console command, run as a subprocess."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from oasis_server.cli import ckpt_main

REPO = Path(__file__).resolve().parents[1]
TINY_CONFIG = REPO / "configs" / "model" / "oasis-tiny.yaml"


def oasis_ckpt(*args: str | Path) -> subprocess.CompletedProcess[str]:
    # The console script installed beside this interpreter (the venv's bin), else whatever PATH has.
    script = Path(sys.executable).with_name("oasis-ckpt")
    command = str(script) if script.exists() else shutil.which("oasis-ckpt")
    assert command, "the oasis-ckpt console script is not installed (pip install -e .)"
    return subprocess.run(
        [command, *map(str, args)], capture_output=True, text=True, timeout=120, cwd=REPO, check=False
    )


@pytest.fixture(scope="module")
def initialised(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "tiny.safetensors"
    result = oasis_ckpt("init", "--config", TINY_CONFIG, "--out", out, "--seed", "7")
    assert result.returncode == 0, result.stderr
    assert f"wrote {out}" in result.stdout
    return out


def test_init_then_inspect(initialised: Path) -> None:
    text = oasis_ckpt("inspect", initialised)
    assert text.returncode == 0, text.stderr
    digest = hashlib.sha256(initialised.read_bytes()).hexdigest()
    for needle in ("oasis-tiny", digest, "trajectory frame: third_person", "random-init", "Qwen2 LLM"):
        assert needle in text.stdout


def test_inspect_json(initialised: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # In-process: the same entry point the console script calls, without another interpreter start.
    assert ckpt_main(["inspect", str(initialised), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["sha256"] == hashlib.sha256(initialised.read_bytes()).hexdigest()
    assert info["train"] == {"kind": "random-init", "seed": 7}
    assert info["num_params"] == sum(info["params_by_part"].values()) > 0


def test_params_prints_the_breakdown() -> None:
    result = oasis_ckpt("params", "--config", REPO / "configs" / "model" / "oasis-base.yaml")
    assert result.returncode == 0, result.stderr
    assert "DA3METRIC-LARGE" in result.stdout and "VLM" in result.stdout and "Total" in result.stdout


def test_errors_are_one_line_with_status_2(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00" * 64)
    result = oasis_ckpt("inspect", garbage)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1
    assert "not a safetensors file" in result.stderr and "Traceback" not in result.stderr

    usage = oasis_ckpt("init", "--config", TINY_CONFIG)  # --out missing: argparse's own usage error
    assert usage.returncode == 2 and "--out" in usage.stderr


def test_import_of_missing_files_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "import",
        "--config",
        str(TINY_CONFIG),
        "--vlm",
        str(tmp_path / "no-such-vlm"),
        "--da3",
        str(tmp_path / "no-da3"),
        "--out",
        str(tmp_path / "out.safetensors"),
    ]
    assert ckpt_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such directory" in err and str(tmp_path / "no-such-vlm") in err
    assert not (tmp_path / "out.safetensors").exists()
