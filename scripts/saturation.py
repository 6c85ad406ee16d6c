#!/usr/bin/env python3
"""Server CPU per step at saturation (scripts/saturation.sh is its entry point).

One zmpc-server runs pinned to core 1 and one zmpc-load to core 0 (`taskset`), the
server's step-rate limit lifted (`--step-rate-factor 0`). For each session config (the
paper's, Np = 20, Nc = 3, −10 ≤ Δu ≤ 10; the 4×4 MIMO plant of the step benchmark,
control/benches/four_by_four.json, 20 unknowns and 200 rows by the active set) and each
number of sessions (1, 100, 1000), the total step rate climbs a ladder. Each rung is one
streamed run of SECONDS s, every session at the same rate (its `ts`), a 2 ms deadline.
Rungs slower than 4 Hz a session are skipped (beyond ts = 0.25 s the paper's
cart is too unstable a sample for its default weights). A rung
holds when the round trip's p99 is under 2 ms and 98 % of the Measurements sent are
answered within the deadline; the ladder stops at the first rung that does not hold,
or whose carts could not send 95 % of its samples (the sessions start spread over one
sample time, so a run of d seconds has sessions × (d / ts − 1/2) of them).

Each case starts with a warm-up run at its first rung, not counted: the first
Measurements on a fresh server's sessions cost zenoh's routing more (it computes the
route of each new key against every declared subscriber; with 1000 fresh sessions the
first second loses about two samples a session), and the table is about the steady
state.

For each case it prints the highest rung that holds (the steps a second one server
core sustains), its p50, p99 and deadline misses, the server's CPU there (% of one core, from /proc)
and its CPU per step (CPU time over the steps answered), and the first rung that did
not hold with what broke it. One cart waits for each Command before its next sample,
so a single session is bounded by its own round trip, not by the server.
"""
import argparse
import json
import pathlib
import shutil
import sys
import tempfile

from ab import ROOT, Server, load

BINARIES = ROOT / "target" / "release"
LADDER = [500, 1000, 2000, 3000, 4000, 6000, 8000, 10000, 12000, 14000, 16000, 20000, 24000, 28000, 32000]
P99_BOUND_US = 2000.0
ANSWERED = 0.98
SENT = 0.95
SLOWEST_TS = 0.25
SERVER_CORE, LOADER_CORE = ["taskset", "-c", "1"], ["taskset", "-c", "0"]


def configs():
    """The session configs by name, each as a function of its sample time."""
    four = json.loads((ROOT / "control" / "benches" / "four_by_four.json").read_text())
    return {
        "paper (Np 20, Nc 3)": lambda ts: {"ts": ts},
        "4×4 MIMO (Np 30, Nc 5, active set)": lambda ts: {**four, "ts": ts},
    }


def rung(loader, server, work, config, sessions, total, seconds):
    """One run of `sessions` sessions at `total` steps a second: its report."""
    path = work / "config.json"
    path.write_text(json.dumps(config(sessions / total)))
    arguments = ["--sessions", str(sessions), "--mode", "stream", "--config", str(path),
                 "--deadline", str(P99_BOUND_US / 1e6)]
    return load(loader, server, arguments, seconds, launcher=LOADER_CORE)


def answered_per_second(report):
    return report["answered"] / report["elapsed_s"]


def verdict(report, sessions, total, seconds):
    """Why a rung of `total` steps a second does not hold, or None if it does."""
    p99 = report["round_trip_us"]["p99"]
    samples = sessions * (seconds * total / sessions - 0.5)
    if report["sent"] < SENT * samples:
        return (f"the carts sent {report['sent']} of {samples:.0f} samples "
                f"({report['sent'] / report['elapsed_s']:.0f} steps/s; each waits for its Command)")
    if p99 >= P99_BOUND_US:
        return f"p99 {p99:.0f} µs"
    if report["answered"] < ANSWERED * report["sent"]:
        return f"{report['deadline_misses']} of {report['sent']} past the deadline"
    return None


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--sessions", type=int, nargs="+", default=[1, 100, 1000])
    args = parser.parse_args()
    loader = BINARIES / "zmpc-load"
    print(f"One server core (taskset -c 1), the loader on the other; streamed, {args.seconds:g} s a rung, "
          f"p99 < {P99_BOUND_US / 1000:g} ms and {ANSWERED:.0%} answered within it to hold.")
    print()
    print("| session | sessions | steps/s held | p50 µs | p99 µs | misses per 10 000 | server CPU % "
          "| server CPU µs per step | next rung: what broke |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, config in configs().items():
        for sessions in args.sessions:
            work = pathlib.Path(tempfile.mkdtemp(prefix="saturation-"))
            server = Server(BINARIES / "zmpc-server", work, "saturation",
                            flags=["--step-rate-factor", "0"], launcher=SERVER_CORE)
            held, broke = None, "–"
            rungs = [total for total in LADDER if total / sessions <= 10_000 and sessions / total <= SLOWEST_TS]
            try:
                rung(loader, server, work, config, sessions, rungs[0], 3.0)
                for total in rungs:
                    report = rung(loader, server, work, config, sessions, total, args.seconds)
                    reason = verdict(report, sessions, total, args.seconds)
                    print(f"{name}, {sessions} sessions, {total} steps/s: "
                          f"p99 {report['round_trip_us']['p99']:.0f} µs, {reason or 'holds'}", file=sys.stderr)
                    if reason:
                        broke = f"{total}: {reason}"
                        break
                    held = (total, report)
            finally:
                server.stop()
                shutil.rmtree(work, ignore_errors=True)
            if held is None:
                print(f"| {name} | {sessions} | none | – | – | – | – | – | {broke} |")
                continue
            total, report = held
            cpu = report["server_cpu_percent"]
            per_step = 1e4 * cpu / max(1.0, answered_per_second(report))
            rt = report["round_trip_us"]
            misses = 1e4 * report["deadline_misses"] / max(1, report["sent"])
            print(f"| {name} | {sessions} | {total} | {rt['p50']:.0f} | {rt['p99']:.0f} | {misses:.0f} | {cpu:.0f} "
                  f"| {per_step:.1f} | {broke} |")


if __name__ == "__main__":
    main()
