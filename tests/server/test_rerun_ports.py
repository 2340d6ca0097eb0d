"""``--rerun serve``'s ports and bind address (--rerun-port, --rerun-web-port, --rerun-bind) on both sides, and the
one-line refusal when another process serves Rerun there already."""

from __future__ import annotations

import argparse
import contextlib
import socket

import pytest

from oasis_client.viz import ExecutionViz, RerunSink, add_rerun_argument, new_recording_id, rerun_sink

pytest.importorskip("rerun")


def free_ports(n: int) -> list[int]:
    """``n`` distinct ports free on every interface just now (Rerun's web viewer binds 0.0.0.0)."""
    with contextlib.ExitStack() as stack:
        socks = [stack.enter_context(socket.create_server(("0.0.0.0", 0))) for _ in range(n)]
        return [s.getsockname()[1] for s in socks]


def accepts(host: str, port: int) -> bool:
    try:
        socket.create_connection((host, port), timeout=5).close()
    except ConnectionRefusedError:
        return False
    return True


def sink_from(*argv: str) -> RerunSink:
    parser = argparse.ArgumentParser()
    add_rerun_argument(parser)
    return rerun_sink(parser.parse_args(list(argv)))


def test_rerun_serve_options_default_to_loopback_and_rerun_s_ports() -> None:
    assert sink_from("--rerun", "serve") == RerunSink(mode="serve", grpc_port=9876, web_port=9090, bind="127.0.0.1")
    sink = sink_from("--rerun", "serve", "--rerun-port", "7001", "--rerun-web-port", "7002", "--rerun-bind", "0.0.0.0")
    assert (sink.grpc_port, sink.web_port, sink.bind) == (7001, 7002, "0.0.0.0")
    assert sink.grpc_url == "rerun+http://127.0.0.1:7001/proxy"  # the URL for a viewer on this machine


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rerun", "save", "x.rrd", "--rerun-port", "7001"], "apply to --rerun serve, not save"),
        (["--rerun-bind", "0.0.0.0"], "apply to --rerun serve, not off"),
        (["--rerun", "serve", "--rerun-port", "70000"], "--rerun-port 70000 is not in 1..65535"),
        (["--rerun", "serve", "--rerun-web-port", "9876"], "must differ, both are 9876"),
        (["--rerun", "serve", "--rerun-bind", "robot-pc"], "--rerun-bind 'robot-pc' is not an IPv4 address"),
    ],
)
def test_bad_rerun_serve_options_name_the_problem(argv: list[str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        sink_from(*argv)


def test_robot_side_serve_binds_loopback_and_refuses_taken_ports_in_one_line(capfd) -> None:
    grpc_port, web_port = free_ports(2)
    sink = RerunSink(mode="serve", grpc_port=grpc_port, web_port=web_port)
    with ExecutionViz(sink, new_recording_id()) as viz:
        assert viz.viewer_url is not None and f":{web_port}/" in viz.viewer_url
        assert accepts("127.0.0.1", grpc_port)
        assert not accepts("127.0.0.2", grpc_port), "the gRPC server binds more than 127.0.0.1"
        with pytest.raises(OSError) as info:
            ExecutionViz(sink, new_recording_id())
    assert str(info.value) == (
        f"--rerun serve: port {grpc_port} on 127.0.0.1 for Rerun's gRPC server is taken (Address already in use): "
        f"to log into the Rerun served there use --rerun connect rerun+http://127.0.0.1:{grpc_port}/proxy, "
        "or serve on other ports with --rerun-port and --rerun-web-port"
    )
    assert "re_sdk" not in capfd.readouterr().err  # refused before Rerun tried (and logged its own errors)


def test_a_second_oasis_serve_on_the_same_rerun_ports_says_to_connect(served, launch_serve, tiny_checkpoint) -> None:
    grpc_port, web_port = free_ports(2)
    rerun = ("--rerun", "serve", "--rerun-port", str(grpc_port), "--rerun-web-port", str(web_port))
    with served(tiny_checkpoint, *rerun) as first:
        first.wait_for_log(rf"Rerun viewer: http://127\.0\.0\.1:{web_port}/", 10)
        assert accepts("127.0.0.1", grpc_port) and not accepts("127.0.0.2", grpc_port)
        second = launch_serve("--ckpt", str(tiny_checkpoint), *rerun)
        assert second.proc.wait(120) == 2
        second.wait_for_log("error", 10)
        assert second.log().splitlines() == [
            f"oasis-serve: error: --rerun serve: port {grpc_port} on 127.0.0.1 for Rerun's gRPC server is taken "
            f"(Address already in use): to log into the Rerun served there use --rerun connect "
            f"rerun+http://127.0.0.1:{grpc_port}/proxy, or serve on other ports with --rerun-port and --rerun-web-port"
        ]
