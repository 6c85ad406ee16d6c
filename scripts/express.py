#!/usr/bin/env python3
"""The Python client's streaming path with and without `express` on its measurement
publisher, against a real zmpc-server on loopback, in one run.

Both variants publish exactly what `zmpc.Stream.send` publishes and wait for the
Command on the session's command key, as `Stream.recv` does; only the publisher's
`express` flag differs. They alternate in rounds, so that drift of the machine falls
on both alike. Prints one markdown table row per variant and pace: p50 and p99 of the
round trip in µs, and the ratio express / not express.

    .venv/bin/python scripts/express.py [--samples 2000] [--rounds 4]

Needs target/release/zmpc-server (cargo build --release -p zmpc-server) and the
`zmpc` package (pip install ./client/python).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import socket
import subprocess
import tempfile
import threading
import time
import urllib.request
from typing import Dict, List

import zenoh

import zmpc

ROOT = pathlib.Path(__file__).resolve().parent.parent
SERVER = ROOT / "target" / "release" / "zmpc-server"
SESSION = "express"


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def quantile(values: List[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[round((len(ordered) - 1) * q)]


def run_variant(endpoint: str, express: bool, samples: int, period: float, first_seq: int) -> List[float]:
    """Round trips in µs of `samples` Measurements, each sent once the last Command came
    back (period 0) or on a fixed period."""
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    arrived = threading.Event()
    answered: Dict[str, int] = {"seq": 0}

    def on_command(sample: "zenoh.Sample") -> None:
        answered["seq"] = json.loads(sample.payload.to_bytes())["seq"]
        arrived.set()

    subscriber = session.declare_subscriber(f"zmpc/session/{SESSION}/command", on_command)
    publisher = session.declare_publisher(f"zmpc/session/{SESSION}/measurement", express=express)
    round_trips = []
    next_send = time.perf_counter()
    for seq in range(first_seq, first_seq + samples):
        if period > 0:
            next_send += period
            while time.perf_counter() < next_send:
                time.sleep(max(0.0, next_send - time.perf_counter() - 0.0005))
        payload = json.dumps({"seq": seq, "state": [0.0, 0.0, 0.01, 0.0], "reference": 0.0}).encode()
        arrived.clear()
        sent = time.perf_counter()
        publisher.put(payload)
        while answered["seq"] != seq:
            if not arrived.wait(1.0):
                raise TimeoutError(f"no Command for seq {seq}")
            arrived.clear()
        round_trips.append((time.perf_counter() - sent) * 1e6)
    subscriber.undeclare()
    publisher.undeclare()
    session.close()
    return round_trips


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=2000, help="Measurements per variant, pace and round")
    parser.add_argument("--rounds", type=int, default=4, help="alternating rounds of both variants")
    args = parser.parse_args()
    zenoh_port, http_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    with tempfile.TemporaryDirectory() as data:
        server = subprocess.Popen(
            # Back to back is far above a session's step rate: the limit is lifted.
            [str(SERVER), "--listen", endpoint, "--http", f"127.0.0.1:{http_port}", "--data-dir", data,
             "--step-rate-factor", "0"],
            stdin=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            for _ in range(100):
                try:
                    urllib.request.urlopen(f"http://127.0.0.1:{http_port}/healthz", timeout=1).read()
                    break
                except OSError:
                    time.sleep(0.1)
            with zmpc.Client(endpoint, timeout=5.0) as client:
                client.configure(SESSION, {})
            results: Dict[tuple, List[float]] = {}
            seq = 1
            for _ in range(args.rounds):
                for pace, period in (("back to back", 0.0), ("100 Hz", 0.01)):
                    for express in (False, True):
                        samples = args.samples if period == 0 else max(1, args.samples // 4)
                        times = run_variant(endpoint, express, samples, period, seq)
                        seq += samples
                        results.setdefault((pace, express), []).extend(times)
        finally:
            server.terminate()
            server.wait(timeout=10)
    print("| pace | express | samples | p50 µs | p99 µs | p50 express / not |")
    print("|---|---|---|---|---|---|")
    for pace in ("back to back", "100 Hz"):
        plain = results[(pace, False)]
        for express in (False, True):
            times = results[(pace, express)]
            ratio = quantile(times, 0.5) / quantile(plain, 0.5)
            print(
                f"| {pace} | {'yes' if express else 'no'} | {len(times)} | {quantile(times, 0.5):.0f} "
                f"| {quantile(times, 0.99):.0f} | {ratio:.2f}× |"
            )


if __name__ == "__main__":
    main()
