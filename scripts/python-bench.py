#!/usr/bin/env python3
"""The Python client against raw eclipse-zenoh and OpEn's TCP solver server, in one run.

Three servers run on loopback as their own processes:
- `zmpc-server`, the real service, with one session per path on the paper's QP
  (the default config: Np = 20, Nc = 3, Ts = 0.1 s, -10 <= du <= 10);
- `zmpc-load echo`, a zenoh router that answers step queries and measurement puts
  with a canned Command of the usual size and computes nothing: the raw baseline;
- OpEn 0.11's generated TCP server (opengen from PyPI, built locally under
  target/open-bench, never committed) on the same QP: min over dU of
  dU'(Phi'Phi + rw I)dU - 2 dU' Phi'(Rs - F x_aug) subject to -10 <= dU <= 10,
  parametrised by x_aug and r.

Every path sends the measurements of the paper's closed loop (150 samples, a 1 m step
at t = 1 s, cycled) and times each round trip with perf_counter, back to back and
paced at 100 Hz. The paths alternate in rounds, so that drift of the machine falls on
all alike. Before timing, the OpEn solutions are checked against zmpc's Commands on
the same samples. The server's own handling time (zmpc_step_handling_seconds) is read
from GET /metrics around the paced zmpc rounds.

    scripts/python-bench.sh [--rounds 3] [--samples 2000] [--write]

(the wrapper builds the binaries and a virtual environment with opengen; --write
replaces the table between the python-bench markers in
docs/benchmarks-analysis.md).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import pathlib
import platform
import queue
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
import urllib.request
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import orjson
import zenoh

import zmpc

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "reference"))
import derive_reference as paper  # noqa: E402  (the independent numpy derivation)

SERVER = ROOT / "target" / "release" / "zmpc-server"
LOAD = ROOT / "target" / "release" / "zmpc-load"
OPEN_DIR = ROOT / "target" / "open-bench"
OPEN_NAME = "paper_qp"
BEGIN, END = "<!-- python-bench:begin -->", "<!-- python-bench:end -->"
PERIOD_100HZ = 0.01
HANDLING, SEND = "zmpc_step_handling_seconds", "zmpc_step_send_seconds"


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def quantile(values: Sequence[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[round((len(ordered) - 1) * q)]


# ---------------------------------------------------------------------------------------
# The workload: the paper's closed loop, from the reference derivation.


class Workload:
    """The closed loop's states and set-points, and OpEn's parameters for each."""

    def __init__(self) -> None:
        self.mpc = paper.Mpc(du=(-10.0, 10.0))
        rows = paper.closed_loop(paper.Mpc(du=(-10.0, 10.0)))
        self.states = [[float(x) for x in row["state"]] for row in rows]
        self.references = [1.0 if k * paper.TS >= 1.0 - 1e-9 * paper.TS else 0.0 for k in range(len(rows))]

    def __len__(self) -> int:
        return len(self.states)

    def open_parameters(self, k: int, first: bool) -> List[float]:
        """x_aug = [x(k) - x(k-1); y(k)] and r, as zmpc forms them; the first sample of
        a session has no x(k-1), and its dx is 0."""
        state = np.array(self.states[k])
        previous = state if first else np.array(self.states[k - 1])
        x_aug = np.concatenate([state - previous, [state[0]]])
        return [float(v) for v in x_aug] + [self.references[k]]

    def measurement(self, seq: int) -> bytes:
        """What zmpc.Client sends for sample seq (the raw baseline's payload)."""
        k = seq % len(self)
        return json.dumps({"seq": seq, "state": self.states[k], "reference": self.references[k]}).encode()


# ---------------------------------------------------------------------------------------
# OpEn: the generated server, and its two clients.


def build_open(workload: Workload) -> pathlib.Path:
    """Generates and builds OpEn's TCP server for the paper's QP (once); its binary."""
    binary = OPEN_DIR / OPEN_NAME / f"tcp_iface_{OPEN_NAME}" / "target" / "release" / f"tcp_iface_{OPEN_NAME}"
    if binary.exists():
        return binary
    import casadi.casadi as cs
    import opengen as og

    mpc = workload.mpc
    hessian = mpc.Phi.T @ mpc.Phi + mpc.rw * np.eye(paper.NC)
    du = cs.SX.sym("du", paper.NC)
    p = cs.SX.sym("p", 6)  # x_aug = [dx (4); y] and r
    x_aug, r = p[0:5], p[5]
    error = r * cs.DM.ones(paper.NP) - cs.mtimes(cs.DM(mpc.F), x_aug)
    cost = cs.mtimes([du.T, cs.DM(hessian), du]) - 2 * cs.mtimes([du.T, cs.DM(mpc.Phi.T), error])
    bounds = og.constraints.Rectangle([-10.0] * paper.NC, [10.0] * paper.NC)
    problem = og.builder.Problem(du, p, cost).with_constraints(bounds)
    meta = og.config.OptimizerMeta().with_optimizer_name(OPEN_NAME)
    build = (
        og.config.BuildConfiguration()
        .with_build_directory(str(OPEN_DIR))
        .with_build_mode("release")
        .with_tcp_interface_config(og.config.TcpServerConfiguration(bind_port=8333))
    )
    # PANOC with its fixed-point residual at 1e-7 and room to reach it: OpEn's default
    # (1e-4, 500 iterations) stops up to 0.3 N from the optimum on this ill-conditioned
    # Hessian. The check reports how far it lands from zmpc's exact solution.
    solver = og.config.SolverConfiguration().with_tolerance(1e-7).with_max_inner_iterations(5000)
    og.builder.OpEnOptimizerBuilder(problem, meta, build, solver).build()
    if not binary.exists():
        raise SystemExit(f"opengen built no server at {binary}")
    return binary


def open_request(parameters: Sequence[float]) -> bytes:
    return ('{"Run":{"parameter":[' + ",".join(repr(v) for v in parameters) + "]}}").encode()


def open_bare(port: int, parameters: Sequence[float]) -> Dict:
    """One OpEn call through a bare socket: its protocol is one request per connection."""
    with socket.create_connection(("127.0.0.1", port)) as connection:
        connection.sendall(open_request(parameters))
        connection.shutdown(socket.SHUT_WR)
        chunks = []
        while True:
            chunk = connection.recv(4096)
            if not chunk:
                break
            chunks.append(chunk)
    return json.loads(b"".join(chunks))


# ---------------------------------------------------------------------------------------
# The paths. Each is a function of seq that does one round trip.


def zenoh_session(endpoint: str, low_latency: bool) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    if low_latency:  # as zmpc.Client(low_latency=True) sets it
        config.insert_json5("transport/unicast/lowlatency", "true")
        config.insert_json5("transport/unicast/qos/enabled", "false")
    return zenoh.open(config)


class Path:
    """One way of doing a round trip: its name, the peer it reaches, the call (a
    function of seq), and the path it is compared with."""

    def __init__(self, name: str, peer: str, call: Callable[[int], object], baseline: Optional[str] = None):
        self.name, self.peer, self.call, self.baseline = name, peer, call, baseline


class Paths:
    """Every path, over the zenoh sessions and clients they need."""

    def __init__(self, workload: Workload, endpoints: Dict[str, str], open_port: Optional[int]):
        self.workload = workload
        self.closing: List[Callable[[], object]] = []
        self.paths: List[Path] = []
        for suffix, low_latency in (("", False), (", low-latency", True)):
            self.add_raw(endpoints[f"echo{suffix}"], suffix, low_latency)
        for suffix, low_latency in (("", False), (", low-latency", True)):
            for peer in ("echo", "server"):
                if peer == "echo" and low_latency:
                    continue
                self.add_zmpc(endpoints[f"{peer}{suffix}"], peer + suffix, low_latency)
        if open_port is not None:
            from opengen.tcp.optimizer_tcp_manager import OptimizerTcpManager

            manager = OptimizerTcpManager(ip="127.0.0.1", port=open_port)
            w = workload
            self.paths.append(Path("OpEn, opengen client", "open", lambda seq: manager.call(w.open_parameters(seq % len(w), False))))
            self.paths.append(Path("OpEn, bare socket", "open", lambda seq: open_bare(open_port, w.open_parameters(seq % len(w), False))))

    def add_raw(self, endpoint: str, suffix: str, low_latency: bool) -> None:
        """zenoh itself: a put answered on a subscriber's channel (zenoh's z_ping) or
        through a Python callback, and a get by session or by declared querier."""
        w, raw = self.workload, zenoh_session(endpoint, low_latency)
        subscriber = raw.declare_subscriber("zmpc/session/raw/command")
        publisher = raw.declare_publisher("zmpc/session/raw/measurement")
        handed_over: "queue.SimpleQueue[bytes]" = queue.SimpleQueue()
        callback_subscriber = raw.declare_subscriber(
            "zmpc/session/raw-callback/command", lambda sample: handed_over.put(sample.payload.to_bytes())
        )
        callback_publisher = raw.declare_publisher("zmpc/session/raw-callback/measurement")
        querier = raw.declare_querier("zmpc/session/raw/step", consolidation=zenoh.ConsolidationMode.NONE, timeout=5.0)

        def first(replies) -> bytes:
            for reply in replies:
                return reply.ok.payload.to_bytes()
            raise TimeoutError("no reply")

        def get(seq: int) -> bytes:
            return first(raw.get("zmpc/session/raw/step", payload=w.measurement(seq), timeout=5.0,
                                 consolidation=zenoh.ConsolidationMode.NONE))

        peer = "echo" + suffix
        self.paths += [
            Path(f"raw pub/sub{suffix}", peer,
                 lambda seq: (publisher.put(w.measurement(seq)), subscriber.recv().payload.to_bytes())),
            Path(f"raw get{suffix}", peer, get),
            Path(f"raw querier{suffix}", peer, lambda seq: first(querier.get(payload=w.measurement(seq)))),
        ]
        if not suffix:
            self.paths.insert(1, Path("raw pub/sub, Python callback", peer,
                                      lambda seq: (callback_publisher.put(w.measurement(seq)), handed_over.get(timeout=5.0))))
        for entity in (subscriber, publisher, callback_subscriber, callback_publisher, querier):
            self.closing.append(entity.undeclare)
        self.closing.append(raw.close)

    def add_zmpc(self, endpoint: str, peer: str, low_latency: bool) -> None:
        """zmpc.Client's stream and step, on their sessions at `peer`."""
        w = self.workload
        client = zmpc.Client(endpoint, timeout=5.0, low_latency=low_latency)
        if peer.startswith("server"):
            for session in ("step", "stream"):
                client.configure(session, {})
        stream = client.stream("stream")

        def stream_round_trip(seq: int) -> zmpc.Command:
            stream.send(w.states[seq % len(w)], w.references[seq % len(w)], seq=seq)
            return stream.recv()

        suffix = ", low-latency" if low_latency else ""
        where = "" if peer == "echo" else ", server"
        self.paths += [
            Path(f"zmpc stream{where}{suffix}", peer, stream_round_trip, f"raw pub/sub{suffix}"),
            Path(f"zmpc step{where}{suffix}", peer,
                 lambda seq: client.step("step", w.states[seq % len(w)], w.references[seq % len(w)], seq=seq),
                 f"raw get{suffix}"),
        ]
        self.closing += [stream.close, client.close]
        if peer == "server":
            self.client = client

    def close(self) -> None:
        for close in self.closing:
            close()


def check_open(workload: Workload, client: zmpc.Client, open_port: int) -> Tuple[float, Dict[str, int]]:
    """The largest |du_OpEn - du_zmpc| over the closed loop, each solving the same QP,
    and the count of OpEn's exit statuses."""
    client.configure("check", {})
    largest, statuses = 0.0, {}
    for k in range(len(workload)):
        command = client.step("check", workload.states[k], workload.references[k], seq=k + 1)
        solution = open_bare(open_port, workload.open_parameters(k, k == 0))
        if solution.get("type") == "Error" or "solution" not in solution:
            raise SystemExit(f"OpEn refused sample {k}: {solution}")
        largest = max(largest, abs(solution["solution"][0] - command.du))
        statuses[solution["exit_status"]] = statuses.get(solution["exit_status"], 0) + 1
    return largest, statuses


def python_work(workload: Workload) -> List[List[str]]:
    """What the client computes per round trip, in process (timeit, best of 5)."""
    from zmpc._client import _decode_command, _measurement

    state, reference = workload.states[20], workload.references[20]
    command = json.dumps({"seq": 12, "u": [1.234567890123], "du": [0.123456789012], "u_plan": [1.234567890123] * 3,
                          "cost": 12.34567890123, "status": "unconstrained", "iterations": 0, "active": [],
                          "violation": 0.0, "solve_ns": 1000, "server": "0123456789abcdef0123456789abcdef"}).encode()
    decoded = json.loads(command)
    parts = [
        ("encode the Measurement (dict, orjson)", lambda: _measurement(12, state, reference, None, None)),
        ("decode the Command's JSON, json module", lambda: json.loads(command)),
        ("decode the Command's JSON, orjson (the client's)", lambda: orjson.loads(command)),
        ("build the Command object", lambda: zmpc.Command.from_dict(decoded)),
        ("decode and build (`recv`'s work)", lambda: _decode_command(command)),
    ]
    rows = []
    for name, call in parts:
        best = min(timeit.repeat(call, number=20000, repeat=5)) / 20000
        rows.append([name, f"{best * 1e6:.2f}"])
    return rows


def time_path(call: Callable[[int], object], samples: int, period: float, first_seq: int) -> List[float]:
    """Round trips in µs of `samples` calls, back to back (period 0) or on a period."""
    times = []
    next_send = time.perf_counter()
    for seq in range(first_seq, first_seq + samples):
        if period > 0:
            next_send += period
            pause = next_send - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
        start = time.perf_counter()
        call(seq)
        times.append((time.perf_counter() - start) * 1e6)
    return times


def scrape(http: str) -> Dict[str, float]:
    text = urllib.request.urlopen(f"http://{http}/metrics", timeout=5).read().decode()
    values = {}
    for line in text.splitlines():
        if line.startswith((HANDLING, SEND)):
            name, value = line.rsplit(" ", 1)
            values[name] = float(value)
    return values


def histogram(deltas: Dict[str, float], metric: str) -> Tuple[float, float, float]:
    """Of `metric` over the deltas: (p50 µs, interpolated within its bucket; mean µs;
    % of samples at or under 20 µs)."""
    count = deltas.get(f"{metric}_count", 0.0)
    if count == 0:
        return math.nan, math.nan, math.nan
    buckets = sorted(
        (float(name.split('le="')[1].rstrip('"}')), value)
        for name, value in deltas.items()
        if name.startswith(f"{metric}_bucket")
    )
    lower, below, p50 = 0.0, 0.0, math.nan
    for bound, cumulative in buckets:
        if cumulative >= count / 2:
            share = (count / 2 - below) / max(cumulative - below, 1.0)
            p50 = 1e6 * (lower + share * (bound - lower)) if math.isfinite(bound) else 1e6 * lower
            break
        lower, below = bound, cumulative
    under_20 = 100 * dict(buckets).get(2e-05, 0.0) / count
    return p50, 1e6 * deltas[f"{metric}_sum"] / count, under_20


def wait_http(http: str) -> None:
    for _ in range(200):
        try:
            urllib.request.urlopen(f"http://{http}/healthz", timeout=1).read()
            return
        except OSError:
            time.sleep(0.05)
    raise SystemExit("zmpc-server did not start")


def wait_zenoh(endpoint: str) -> None:
    host, port = endpoint.split("/")[1].rsplit(":", 1)
    for _ in range(200):
        try:
            socket.create_connection((host, int(port)), timeout=1).close()
            return
        except OSError:
            time.sleep(0.05)
    raise SystemExit(f"nothing listens on {endpoint}")


def markdown(rows: List[List[str]], header: List[str]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=500, help="back-to-back calls per path and round")
    parser.add_argument("--paced", type=int, default=100, help="calls at 100 Hz per path and round")
    parser.add_argument("--rounds", type=int, default=10, help="rounds over all paths")
    parser.add_argument("--no-open", action="store_true", help="leave OpEn out (no opengen)")
    parser.add_argument("--write", action="store_true", help="write the table into docs/")
    args = parser.parse_args()

    workload = Workload()
    open_binary = None if args.no_open else build_open(workload)
    endpoints = {peer: f"tcp/127.0.0.1:{free_port()}" for peer in ("server", "server, low-latency", "echo", "echo, low-latency")}
    https = {peer: f"127.0.0.1:{free_port()}" for peer in ("server", "server, low-latency")}
    open_port = free_port()
    processes = []
    with tempfile.TemporaryDirectory() as data:
        try:
            quiet = {"stdin": subprocess.DEVNULL, "stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
            for peer, flags in (("server", []), ("server, low-latency", ["--low-latency"])):
                # Back to back is far above a session's step rate: the limit is lifted.
                processes.append(subprocess.Popen(
                    [str(SERVER), "--listen", endpoints[peer], "--http", https[peer], "--data-dir",
                     os.path.join(data, str(len(processes))), "--step-rate-factor", "0", *flags], **quiet))
            for peer, flags in (("echo", []), ("echo, low-latency", ["--low-latency"])):
                processes.append(subprocess.Popen(
                    [str(LOAD), "echo", "--listen", endpoints[peer], "--rate", "10", *flags], **quiet))
            if open_binary is not None:
                processes.append(subprocess.Popen(
                    [str(open_binary), "--ip", "127.0.0.1", "--port", str(open_port)], **quiet))
                wait_zenoh(f"tcp/127.0.0.1:{open_port}")
            for http in https.values():
                wait_http(http)
            for endpoint in endpoints.values():
                wait_zenoh(endpoint)
            paths = Paths(workload, endpoints, None if open_binary is None else open_port)
            open_check = None if open_binary is None else check_open(workload, paths.client, open_port)
            times: Dict[Tuple[str, str], List[float]] = {}
            handling: Dict[Tuple[str, str], Dict[str, float]] = {}
            seq = 1000
            for _ in range(args.rounds):
                for path in paths.paths:
                    time_path(path.call, 20, 0.0, seq)  # warm-up
                    seq += 20
                    for pace, period, samples in (("back to back", 0.0, args.samples), ("100 Hz", PERIOD_100HZ, args.paced)):
                        http = https.get(path.peer)
                        before = scrape(http) if http else None
                        times.setdefault((path.name, pace), []).extend(time_path(path.call, samples, period, seq))
                        seq += samples
                        if http:
                            after = scrape(http)
                            total = handling.setdefault((path.name, pace), {})
                            for key, value in after.items():
                                total[key] = total.get(key, 0.0) + value - before.get(key, 0.0)
            paths.close()
        finally:
            for process in processes:
                process.terminate()
            for process in processes:
                process.wait(timeout=10)

    median = {key: statistics.median(values) for key, values in times.items()}
    rows = []
    for pace in ("back to back", "100 Hz"):
        for path in paths.paths:
            values = times[(path.name, pace)]
            p50 = median[(path.name, pace)]
            ratio = "–"
            if path.baseline:
                # A step is compared with the faster of zenoh's two ways to query.
                candidates = [path.baseline]
                if path.baseline.startswith("raw get"):
                    candidates.append(path.baseline.replace("raw get", "raw querier"))
                baseline = min(candidates, key=lambda name: median[(name, pace)])
                ratio = f"{p50 / median[(baseline, pace)]:.2f}× {baseline}"
            against_open = "–"
            if path.peer.startswith("server") and ("OpEn, opengen client", pace) in median:
                against_open = f"{p50 / median[('OpEn, opengen client', pace)]:.2f}×"
            rows.append([pace, path.name, path.peer, str(len(values)), f"{p50:.0f}", f"{quantile(values, 0.99):.0f}",
                         ratio, against_open])
    header = ["pace", "path", "peer", "samples", "p50 µs", "p99 µs", "p50 / raw zenoh", "p50 / OpEn's client"]
    lines = [markdown(rows, header), ""]
    lines += ["The client's own work per round trip, in process:", "",
              markdown(python_work(workload), ["part", "µs"]), ""]
    handling_rows = []
    for (name, pace), deltas in sorted(handling.items()):
        p50, mean, under = histogram(deltas, HANDLING)
        send_p50, send_mean, _ = histogram(deltas, SEND)
        handling_rows.append([pace, name, f"{p50:.1f}", f"{mean:.1f}", f"{under:.0f} %", f"{send_p50:.1f}",
                              f"{send_mean:.1f}", f"{mean - send_mean:.1f}"])
    lines += ["The server's handling of the same steps (`zmpc_step_handling_seconds`, and `zmpc_step_send_seconds` "
              "for zenoh's reply or put within it; p50s interpolated within their buckets):", "",
              markdown(handling_rows, ["pace", "path", "handling p50 µs", "mean µs", "steps ≤ 20 µs", "send p50 µs",
                                       "send mean µs", "before the send, mean µs"]), ""]
    if open_check is not None:
        largest, statuses = open_check
        exits = ", ".join(f"{status} {count}" for status, count in sorted(statuses.items()))
        lines.append(f"- OpEn against zmpc on the same {len(workload)} QPs: largest |du difference| {largest:.1e} "
                     f"(OpEn's exit statuses: {exits}).")
    stamp = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    lines.append(f"- `scripts/python-bench.sh --rounds {args.rounds} --samples {args.samples} --paced {args.paced}` on "
                 f"{datetime.date.today()} at commit {stamp}, Python {platform.python_version()}, "
                 f"eclipse-zenoh {zenoh.__version__ if hasattr(zenoh, '__version__') else '1.10'}.")
    text = "\n".join(lines)
    print(text)
    if args.write:
        for doc in ("docs/benchmarks-analysis.md",):
            path = ROOT / doc
            content = path.read_text()
            if BEGIN not in content:
                raise SystemExit(f"{doc} has no {BEGIN} marker")
            head, rest = content.split(BEGIN, 1)
            _, tail = rest.split(END, 1)
            path.write_text(f"{head}{BEGIN}\n{text}\n{END}{tail}")


if __name__ == "__main__":
    main()
