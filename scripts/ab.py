#!/usr/bin/env python3
"""Measures two commits against each other in one run (scripts/ab.sh is its entry point).

Each commit is checked out in its own `git worktree` and built into target/ab (a target
directory of its own, so the working tree's build is untouched); its zmpc-server and its
in-process step benchmark are copied to target/ab/bin-<commit>, where a later run finds
them again. Both servers then run side by side, and one loader (the HEAD commit's
zmpc-load) drives them in interleaved rounds, the order alternating from round to round:

- 1 cart at 100 Hz by stream, and by query;
- 100 carts at 100 Hz by stream;
- 1000 carts at 10 Hz by query (zenoh matches a query against every queryable);
- the in-process step benchmark (control/benches/step.rs, its per-step table), each
  commit's own binary in turn.

It prints one markdown table: each figure's median over the rounds for BASE and HEAD,
the ratio HEAD / BASE, and each side's spread (min–max over the rounds).
docs/benchmarks-analysis.md says how to read it.
"""
import argparse
import json
import os
import pathlib
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request

ROOT = pathlib.Path(__file__).resolve().parent.parent
TARGET = ROOT / "target" / "ab"
LOADS = [
    ("1 cart, 100 Hz, stream", ["--sessions", "1", "--rate", "100", "--mode", "stream"]),
    ("1 cart, 100 Hz, query", ["--sessions", "1", "--rate", "100", "--mode", "query"]),
    ("100 carts, 100 Hz, stream", ["--sessions", "100", "--rate", "100", "--mode", "stream"]),
    # Many sessions by query: zenoh matches each query against every queryable declared.
    ("1000 carts, 10 Hz, query", ["--sessions", "1000", "--rate", "10", "--mode", "query"]),
]


def git(*args):
    return subprocess.run(["git", *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout.strip()


def build(commit, with_loader):
    """The directory holding `commit`'s zmpc-server and step benchmark, and with
    `with_loader` its zmpc-load."""
    binaries = TARGET / f"bin-{commit[:12]}"
    wanted = ["zmpc-server", "step-bench"] + (["zmpc-load"] if with_loader else [])
    if all((binaries / name).exists() for name in wanted):
        return binaries
    TARGET.mkdir(parents=True, exist_ok=True)
    git("worktree", "prune")  # a run that was interrupted leaves its worktree behind
    tree = pathlib.Path(tempfile.mkdtemp(prefix=f"ab-{commit[:12]}-", dir=TARGET))
    git("worktree", "add", "--detach", str(tree), commit)
    try:
        env = dict(os.environ, CARGO_TARGET_DIR=str(TARGET / "build"))
        # Binaries by name, not by package: the crates have moved between commits.
        cargo = ["cargo", "build", "--release", "--locked", "--bin", "zmpc-server"]
        if with_loader:
            cargo += ["--bin", "zmpc-load"]
        subprocess.run(cargo, cwd=tree, env=env, check=True, stdout=sys.stderr)
        bench = subprocess.run(
            ["cargo", "bench", "--no-run", "--locked", "-p", "zmpc-control", "--bench", "step",
             "--message-format", "json"],
            cwd=tree, env=env, check=True, capture_output=True, text=True)
        executable = [json.loads(line).get("executable") for line in bench.stdout.splitlines()
                      if '"executable"' in line and '"step"' in line]
        executable = [path for path in executable if path]
        if not executable:
            sys.exit(f"no step benchmark was built for {commit}")
        staging = binaries.with_suffix(".partial")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        for name in (name for name in wanted if name != "step-bench"):
            shutil.copy2(TARGET / "build" / "release" / name, staging / name)
        shutil.copy2(executable[-1], staging / "step-bench")
        # A commit built before as BASE alone has no loader: its directory is replaced.
        shutil.rmtree(binaries, ignore_errors=True)
        staging.rename(binaries)
    finally:
        git("worktree", "remove", "--force", str(tree))
    return binaries


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A zmpc-server on its own loopback ports and data directory, with `flags` added,
    started through `launcher` (e.g. `taskset -c 1`) if one is given, and answering its
    health check within `ready_within` seconds."""

    def __init__(self, binary, work, label, flags=(), launcher=(), ready_within=30):
        self.zenoh, self.http = free_port(), free_port()
        self.log = open(work / f"server-{label}.log", "w")
        self.process = subprocess.Popen(
            [*launcher, str(binary), "--listen", f"tcp/127.0.0.1:{self.zenoh}", "--http", f"127.0.0.1:{self.http}",
             "--data-dir", str(work / f"data-{label}"), *flags],
            stdin=subprocess.DEVNULL, stdout=self.log, stderr=self.log, env=dict(os.environ, RUST_LOG="warn"))
        deadline = time.monotonic() + ready_within
        while time.monotonic() < deadline:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{self.http}/healthz", timeout=1)
                return
            except OSError:
                time.sleep(0.1)
        self.stop()
        sys.exit(f"the {label} server did not come up: see {self.log.name}")

    def stop(self):
        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
        self.log.close()


def load(loader, server, arguments, seconds, launcher=()):
    """One zmpc-load run against `server` (started through `launcher` if given): its
    JSON report."""
    run = subprocess.run(
        [*launcher, str(loader), "run", "--connect", f"tcp/127.0.0.1:{server.zenoh}", "--duration", str(seconds),
         "--server-pid", str(server.process.pid), "--json", *arguments],
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=seconds * 4 + 60)
    if run.returncode != 0:
        sys.exit(f"zmpc-load {' '.join(arguments)} failed: {run.stderr[:3000]}")
    line = next(line for line in run.stdout.splitlines() if line.startswith("json "))
    return json.loads(line[5:])["server"]


def step_bench(binary):
    """The per-step table of one step-benchmark run: {scenario: (p50 µs, p99 µs)}. The
    filter matches no criterion benchmark, so only the per-step pass runs."""
    run = subprocess.run([str(binary), "--bench", "no-criterion-benchmark-has-this-name"],
                         stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=900, check=True)
    table, header, scenario = {}, None, ""
    for line in run.stdout.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if line.startswith("| scenario"):
            header = cells
        elif header and line.startswith("|") and not line.startswith("|---") and len(cells) == len(header):
            p50 = header.index("zmpc step p50 µs")
            # A "constrained steps only" row belongs to the scenario above it.
            name = f"{scenario}, {cells[0]}" if not cells[1] else cells[0]
            scenario = cells[0] if cells[1] else scenario
            try:
                table[name] = (float(cells[p50]), float(cells[p50 + 1]))
            except ValueError:
                pass
        elif header and not line.startswith("|"):
            header = None
    return table


def spread(values):
    return f"{min(values):.4g}–{max(values):.4g}"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base")
    parser.add_argument("head", nargs="?", default="HEAD")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    commits = {side: git("rev-parse", "--verify", f"{rev}^{{commit}}") for side, rev in
               (("base", args.base), ("head", args.head))}
    binaries = {side: build(commit, with_loader=side == "head") for side, commit in commits.items()}
    loader = binaries["head"] / "zmpc-load"

    work = pathlib.Path(tempfile.mkdtemp(prefix="ab-run-"))
    servers = {}
    try:
        servers = {side: Server(binaries[side] / "zmpc-server", work, side) for side in commits}
        figures = {}  # (figure, side) -> [value per round]
        for round_ in range(args.rounds):
            order = ["base", "head"] if round_ % 2 == 0 else ["head", "base"]
            for name, arguments in LOADS:
                for side in order:
                    report = load(loader, servers[side], arguments, args.seconds)
                    rt = report["round_trip_us"]
                    for figure, value in ((f"{name}: p50 µs", rt["p50"]), (f"{name}: p99 µs", rt["p99"]),
                                          (f"{name}: misses per 10 000", 1e4 * report["deadline_misses"] / max(1, report["sent"])),
                                          (f"{name}: server CPU %", report["server_cpu_percent"])):
                        if value is not None:
                            figures.setdefault((figure, side), []).append(value)
            for side in order:
                for scenario, (p50, p99) in step_bench(binaries[side] / "step-bench").items():
                    figures.setdefault((f"step bench, {scenario}: p50 µs", side), []).append(p50)
                    figures.setdefault((f"step bench, {scenario}: p99 µs", side), []).append(p99)
            print(f"round {round_ + 1} of {args.rounds} done", file=sys.stderr)
    finally:
        for server in servers.values():
            server.stop()
        shutil.rmtree(work, ignore_errors=True)

    base, head = commits["base"][:10], commits["head"][:10]
    print(f"BASE {base} against HEAD {head}: {args.rounds} interleaved rounds of {args.seconds:g} s a load, "
          f"medians over the rounds, spread min–max")
    print()
    print(f"| figure | BASE {base} | HEAD {head} | HEAD / BASE | BASE spread | HEAD spread |")
    print("|---|---|---|---|---|---|")
    names = list(dict.fromkeys(figure for figure, _ in figures))
    for figure in names:
        b, h = figures.get((figure, "base")), figures.get((figure, "head"))
        if not b or not h:
            print(f"| {figure} | {'–' if not b else f'{statistics.median(b):.4g}'} | "
                  f"{'–' if not h else f'{statistics.median(h):.4g}'} | – | – | – |")
            continue
        mb, mh = statistics.median(b), statistics.median(h)
        ratio = f"{mh / mb:.3f}" if mb else "–"
        print(f"| {figure} | {mb:.4g} | {mh:.4g} | {ratio} | {spread(b)} | {spread(h)} |")


if __name__ == "__main__":
    main()
