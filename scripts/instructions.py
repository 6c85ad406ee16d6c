#!/usr/bin/env python3
"""Counts the instructions a streamed step costs two commits' servers (scripts/instructions.sh
is its entry point).

Wall time on a shared machine moves by ±10 % from round to round; an instruction count
does not. Each commit's zmpc-server (built as scripts/ab.py builds it, into target/ab) runs
under valgrind's callgrind, and the HEAD commit's zmpc-load streams the same carts to it.
Once the sessions are configured and their routes warm, the counters are zeroed, a window
of steps runs, and the counters are dumped; the server's own step count
(zmpc_step_handling_seconds_count at GET /metrics) over the window divides them. So
configuration, the recording's arena and start-up fall outside the window, and what is
left is the steady state: zenoh's receive and send, the runtime's wake-ups, and the step
itself (decode, seq rules, solve, encode, recording).

It prints one markdown table: instructions per step for the whole server process and for
the parts of the step named below (inclusive of what they call), BASE and HEAD, and
HEAD - BASE. docs/benchmarks-analysis.md ("What a step costs in instructions") says how
to read it. Needs valgrind (apt-get install valgrind).
"""
import argparse
import pathlib
import re
import subprocess
import sys
import tempfile
import time
import urllib.request

import ab

# The parts of a step, by the function names that hold them in every commit since
# 5684f78 (an inlined function shows under its caller's name, so each part is a function
# that stays out of line).
PARTS = [
    ("the step's callback (bus::on_measurement)", r"zmpc_server::bus::on_measurement$"),
    ("decode the Measurement (decode_json)", r"zmpc_proto::decode::decode_json$"),
    ("seq rules, estimator and solve (SessionController::answer)", r"zmpc_control::session::SessionController::answer$"),
    ("encode the Command", r"zmpc_proto::message::Command>::serialize$|<zmpc_proto::message::Command as serde_core::ser::Serialize>::serialize$"),
    ("record the sample (Recorder::push)", r"zmpc_server::recorder::Recorder::push$"),
    ("publish the Command (bus::publish_command)", r"zmpc_server::bus::publish_command$"),
    ("allocator (malloc, free and realloc, summed)", r"^(malloc|free|realloc)$"),
]


def metric(http, name):
    """The value of counter `name` at the server's /metrics."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{http}/metrics", timeout=10).read().decode()
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    return 0.0


def inclusive_costs(dump):
    """{function name: inclusive instructions} of a callgrind dump, the file dropped from
    each name and the largest entry kept where a name appears several times."""
    out = subprocess.run(["callgrind_annotate", "--inclusive=yes", "--threshold=100", str(dump)],
                         check=True, capture_output=True, text=True).stdout
    costs, total = {}, None
    for line in out.splitlines():
        match = re.match(r"\s*([\d,]+) \([ \d.]+%\)\s+(\S.*?)(?: \[[^\]]*\])?$", line)
        if not match:
            continue
        count, name = int(match.group(1).replace(",", "")), match.group(2)
        if name.endswith("PROGRAM TOTALS"):
            total = count
            continue
        # "file:function", the file a path without a colon or "???".
        located = re.match(r"^(?:\?\?\?|[^:\s]+\.(?:rs|c|S|h)):(.+)$", name)
        if located:
            name = located.group(1)
        costs[name] = max(costs.get(name, 0), count)
    return total, costs


def measure(binaries, loader, label, args, work):
    """Instructions per step of `binaries`' server: the whole process and each part."""
    server = ab.Server(binaries / "zmpc-server", work, label,
                       launcher=["valgrind", "--tool=callgrind", "--dump-instr=no",
                                 f"--callgrind-out-file={work}/callgrind-{label}.out"],
                       ready_within=120)
    run = None
    try:
        run = subprocess.Popen(
            [str(loader), "run", "--connect", f"tcp/127.0.0.1:{server.zenoh}", "--sessions", str(args.sessions),
             "--rate", str(args.rate), "--duration", str(args.warm + args.window + 5), "--mode", "stream"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        time.sleep(args.warm)
        before = metric(server.http, "zmpc_step_handling_seconds_count")
        subprocess.run(["callgrind_control", "-z", str(server.process.pid)], check=True, capture_output=True)
        time.sleep(args.window)
        subprocess.run(["callgrind_control", "-d", str(server.process.pid)], check=True, capture_output=True)
        steps = metric(server.http, "zmpc_step_handling_seconds_count") - before
        report = run.communicate(timeout=args.warm + args.window + 120)[0]
    finally:
        if run is not None and run.poll() is None:
            run.kill()  # the window failed before the loader's run ended
        server.stop()
    dumps = sorted(work.glob(f"callgrind-{label}.out.*"))
    if not dumps or steps <= 0:
        sys.exit(f"no steps were counted for {label}: see {server.log.name}")
    total, costs = inclusive_costs(dumps[0])
    figures = {"whole server process": total / steps}
    for part, pattern in PARTS:
        found = [count for name, count in costs.items() if re.search(pattern, name)]
        figures[part] = sum(found) / steps if found else None
    misses = next((line.strip() for line in report.splitlines() if line.startswith("samples")), "")
    return figures, int(steps), misses


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base")
    parser.add_argument("head", nargs="?", default="HEAD")
    parser.add_argument("--sessions", type=int, default=10)
    parser.add_argument("--rate", type=float, default=20.0, help="Hz; the carts stay up at 20 Hz")
    parser.add_argument("--warm", type=float, default=12.0, help="seconds before the window")
    parser.add_argument("--window", type=float, default=10.0, help="seconds counted")
    args = parser.parse_args()
    commits = {side: ab.git("rev-parse", "--verify", f"{rev}^{{commit}}") for side, rev in
               (("base", args.base), ("head", args.head))}
    binaries = {side: ab.build(commit, with_loader=side == "head") for side, commit in commits.items()}
    work = pathlib.Path(tempfile.mkdtemp(prefix="instructions-"))
    results = {side: measure(binaries[side], binaries["head"] / "zmpc-load", side, args, work) for side in commits}
    base, head = commits["base"][:10], commits["head"][:10]
    print(f"BASE {base} against HEAD {head}: {args.sessions} carts at {args.rate:g} Hz streamed to a server under "
          f"callgrind, a window of {args.window:g} s after {args.warm:g} s; instructions per step\n")
    for side in commits:
        print(f"- {side} {commits[side][:10]}: {results[side][1]} steps in the window; {results[side][2]}")
    print(f"\n| part of a step | BASE {base} | HEAD {head} | HEAD − BASE | HEAD / BASE |\n|---|---|---|---|---|")
    for figure in results["base"][0]:
        x, y = results["base"][0][figure], results["head"][0][figure]
        cells = [f"{v:.0f}" if v is not None else "–" for v in (x, y)]
        diff = f"{y - x:+.0f}" if x is not None and y is not None else "–"
        ratio = f"{y / x:.3f}" if x and y is not None else "–"
        print(f"| {figure} | {cells[0]} | {cells[1]} | {diff} | {ratio} |")
    print(f"\n(callgrind dumps in {work})")


if __name__ == "__main__":
    main()
