"""The real ``oasis-ckpt`` console command, run as a subprocess."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from oasis_server.cli import ckpt_main

REPO = Path(__file__).resolve().parents[2]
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


def _one_error_line(stderr: str, prefix: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(prefix) and "Traceback" not in stderr, stderr
    return lines[0]


def test_a_wrong_typed_config_value_is_one_line_naming_file_key_and_type(tmp_path: Path) -> None:
    import yaml

    data = yaml.safe_load(TINY_CONFIG.read_text())
    data["featurizer"]["embed_dim"] = "32"
    quoted = tmp_path / "quoted.yaml"
    quoted.write_text(yaml.safe_dump(data))
    result = oasis_ckpt("init", "--config", quoted, "--out", tmp_path / "m.safetensors")
    assert result.returncode == 2 and not (tmp_path / "m.safetensors").exists()
    line = _one_error_line(result.stderr, "oasis-ckpt init: error: ")
    assert f"{quoted}: featurizer.embed_dim: expected an integer, got '32'" in line
    broken = tmp_path / "broken.yaml"
    broken.write_text("name: x\nheads: [1\n")
    result = oasis_ckpt("params", "--config", broken)
    assert result.returncode == 2
    assert f"{broken}: not valid YAML: " in _one_error_line(result.stderr, "oasis-ckpt params: error: ")


def test_a_checkpoint_whose_config_has_a_wrong_typed_value_is_refused_in_one_line(
    initialised: Path, tmp_path: Path, launch_serve: Any
) -> None:
    import safetensors
    import safetensors.torch

    with safetensors.safe_open(str(initialised), "pt") as f:
        metadata = f.metadata()
    tensors = safetensors.torch.load_file(initialised)
    config = json.loads(metadata["oasis.config"])
    config["heads"]["chunk_size"] = "8"
    bad = tmp_path / "bad.safetensors"
    safetensors.torch.save_file(tensors, bad, {**metadata, "oasis.config": json.dumps(config)})
    result = oasis_ckpt("inspect", bad)
    assert result.returncode == 2
    assert "heads.chunk_size: expected an integer, got '8'" in _one_error_line(result.stderr, "oasis-ckpt inspect: ")
    served = launch_serve("--ckpt", str(bad))
    assert served.proc.wait(120) == 1  # oasis-serve binds first, so a model it cannot load is its exit status 1
    served.wait_for_log(r"could not load the model: .*heads\.chunk_size: expected an integer, got '8'", 10)
    assert "Traceback" not in served.log()
