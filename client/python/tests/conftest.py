"""Fixtures: the real zmpc-server binary on free loopback ports, with a temporary data
dir; no mocks."""

import os
import pathlib
import signal
import socket
import subprocess
import sys
import threading

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[3]
TARGET = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release"


def free_port():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="session")
def binaries():
    """Builds (or finds up to date) the release binaries the tests run. The command is
    the one tests/run.sh uses, so that nothing is compiled a second time with other
    features."""
    subprocess.run(
        ["cargo", "build", "--workspace", "--release", "--locked", "--all-targets"],
        cwd=ROOT,
        check=True,
        timeout=1800,
    )
    return {
        "server": TARGET / "zmpc-server",
        "agent": TARGET / "zmpc-agent",
        "router": TARGET / "zmpc-router",
    }


class Process:
    """A binary of the workspace, ready once its stderr shows ``ready``; stopped with
    SIGTERM."""

    def __init__(self, command, ready_line):
        self.process = subprocess.Popen(
            [str(part) for part in command],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env={**os.environ, "NO_COLOR": "1", "RUST_LOG": "info,zenoh=warn"},
            text=True,
        )
        ready = threading.Event()
        self.ready_line = ""

        def drain():
            for line in self.process.stderr:
                if ready_line in line and not ready.is_set():
                    self.ready_line = line
                    ready.set()
            ready.set()

        threading.Thread(target=drain, daemon=True).start()
        if not ready.wait(30) or self.process.poll() is not None:
            self.stop()
            raise RuntimeError(f"{command[0]} did not start")

    def kill(self):
        """SIGKILL, as ``kill -9``."""
        self.process.kill()
        self.process.wait(timeout=5)

    def stop(self):
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5)


class Server(Process):
    def __init__(self, binary, data_dir, extra_args=(), transport="tcp"):
        self.zenoh_port = free_port()
        self.http_port = free_port()
        self.endpoint = f"{transport}/127.0.0.1:{self.zenoh_port}"
        command = [binary, "--listen", self.endpoint, "--http", f"127.0.0.1:{self.http_port}", "--data-dir", data_dir, *extra_args]
        super().__init__(command, "HTTP admin API ready")


@pytest.fixture
def server(binaries, tmp_path):
    running = Server(binaries["server"], tmp_path / "data")
    yield running
    running.stop()


@pytest.fixture
def low_latency_server(binaries, tmp_path):
    running = Server(binaries["server"], tmp_path / "data", ["--low-latency"])
    yield running
    running.stop()


@pytest.fixture
def agent_module():
    """The example agent, imported from client/python/examples/agent.py."""
    sys.path.insert(0, str(ROOT / "client" / "python" / "examples"))
    try:
        import agent  # noqa: PLC0415

        yield agent
    finally:
        sys.path.pop(0)
