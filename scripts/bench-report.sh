#!/usr/bin/env bash
# Regenerates docs/benchmarks.md, all of it, from one run: the first build from a fresh
# clone (scripts/first-build.sh, run first, alone), the in-process step benchmark
# (criterion, with Clarabel on the identical QPs) and the networked round trips at
# N ∈ {1, 100, 1000} sessions × {10, 100} Hz × {stream, query}, plus N ∈ {1, 100} at
# 100 Hz in the low-latency mode (--low-latency on both ends), each against the server
# and, in the same run, against a trivial zenoh echo peer (the baseline). The reading of
# the figures is docs/benchmarks-analysis.md, which the report links to.
#
#   scripts/bench-report.sh [SECONDS_PER_RUN]      (default 10)
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-10}"
out=docs/benchmarks.md
work="$(mktemp -d)"
trap 'kill "${server_pid:-0}" 2>/dev/null || true; rm -rf "$work"' EXIT

echo "== the first build, from a fresh clone" >&2
scripts/first-build.sh > "$work/first-build.md"

cargo build --workspace --release --locked --all-targets
load=target/release/zmpc-load
server=target/release/zmpc-server

echo "== in-process step benchmark" >&2
cargo bench -p zmpc-control --bench step -- --warm-up-time 1 --measurement-time 3 > "$work/bench.txt"

echo "== nonlinear MPC, in process, beside Clarabel and CasADi/IPOPT" >&2
ZMPC_REFERENCE_PYTHON=.venv/bin/python cargo bench -p zmpc-control --bench nonlinear > "$work/nonlinear.txt"

echo "== networked round trips" >&2
rows="$work/rows.md"
: > "$rows"
runs() {
    for sessions in 1 100 1000; do
        for rate in 10 100; do
            for mode in stream query; do echo "$sessions $rate $mode ordinary"; done
        done
    done
    for sessions in 1 100; do
        for mode in stream query; do echo "$sessions 100 $mode low-latency"; done
    done
}
while read -r sessions rate mode transport; do
    flag=()
    [ "$transport" = low-latency ] && flag=(--low-latency)
    zport=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
    hport=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
    rm -rf "$work/data"
    # 10 s of recording per session (60 s by default): 1000 sessions at 100 Hz then fit
    # the default session memory budget (--session-memory-mib 4096).
    RUST_LOG=warn "$server" --listen "tcp/127.0.0.1:$zport" --http "127.0.0.1:$hport" --data-dir "$work/data" \
        --recording-seconds 10 "${flag[@]}" < /dev/null 2> "$work/server.log" &
    server_pid=$!
    for _ in $(seq 100); do curl -sf "127.0.0.1:$hport/healthz" > /dev/null && break; sleep 0.1; done
    echo "   $sessions sessions, $rate Hz, $mode, $transport" >&2
    "$load" run --connect "tcp/127.0.0.1:$zport" --sessions "$sessions" --rate "$rate" --duration "$seconds" \
        --mode "$mode" --baseline --server-pid "$server_pid" "${flag[@]}" --json < /dev/null | grep '^json ' | cut -c6- > "$work/run.json"
    curl -sf "127.0.0.1:$hport/metrics" > "$work/metrics.txt" || : > "$work/metrics.txt"
    kill -TERM "$server_pid"; wait "$server_pid" || true
    python3 - "$work/run.json" "$sessions" "$rate" "$mode" "$transport" "$work/metrics.txt" >> "$rows" <<'PY'
import json, sys
run = json.load(open(sys.argv[1]))
metrics = dict(line.rsplit(" ", 1) for line in open(sys.argv[6]) if line.strip() and not line.startswith("#"))
def mean_us(name):
    count = float(metrics.get(name + "_count", 0))
    return "–" if not count else f"{1e6 * float(metrics[name + '_sum']) / count:.1f}"
s, b = run["server"], run["baseline"]
f = lambda v: "–" if v is None else f"{v:.0f}"
ratio = lambda a, c: "–" if not a or not c else f"{a / c:.2f}×"
rss = s["server_rss_bytes"]
mem = "–" if not rss else f"{rss[0] / 2**20:.1f} → {rss[1] / 2**20:.1f}"
cpu = "–" if s["server_cpu_percent"] is None else f"{s['server_cpu_percent']:.0f}"
print(f"| {sys.argv[2]} | {sys.argv[3]} | {sys.argv[4]} | {sys.argv[5]} | {f(s['round_trip_us']['p50'])} | {f(s['round_trip_us']['p90'])} "
      f"| {f(s['round_trip_us']['p99'])} | {f(s['round_trip_us']['max'])} | {s['deadline_misses']} / {s['sent']} "
      f"| {f(b['round_trip_us']['p50'])} | {f(b['round_trip_us']['p99'])} | {ratio(s['round_trip_us']['p50'], b['round_trip_us']['p50'])} "
      f"| {ratio(s['round_trip_us']['p99'], b['round_trip_us']['p99'])} | {mean_us('zmpc_step_handling_seconds')} "
      f"| {mean_us('zmpc_solve_seconds')} | {cpu} | {mem} |")
PY
done < <(runs)

NONLINEAR_METHOD='`cargo bench -p zmpc-control --bench nonlinear`: the swing-up (N = 60, 4 RK4 substeps, |F| ≤ 40 N, soft |x| ≤ 0.8 m, 241 QP rows) run closed loop once by the real-time iteration (one SQP iteration a sample), then its 160 measured states replayed 20 times into a fresh controller, each phase of each sample timed on its own. The feedback phase is what stands between a Measurement and its Command; the preparation runs after the Command has left. Clarabel 0.11 is set up for and solves each sample'"'"'s condensed QP (the matrices change every sample); CasADi 3.8 with IPOPT solves the same NLP to convergence (tol 1e-12, exact Hessian) at every sample of its own swing-up, warm-started from its shifted solution (`tests/reference/derive_nonlinear.py --timing`), in the same run. The last column is IPOPT'"'"'s p50 over the row'"'"'s.'

{
    echo "# Benchmarks"
    echo
    echo "Generated by \`scripts/bench-report.sh $seconds\` on $(date -u +%Y-%m-%d) at commit $(git rev-parse --short HEAD)."
    echo "Machine: $(nproc) cores of \"$(lscpu | sed -n 's/^Model name: *//p')\", $(free -g | awk '/Mem:/ {print $2}') GiB, $(uname -sr), $(rustc --version)."
    echo "Absolute times on these shared machines drift by 10–30 % between runs; the ratios, measured in the same run, are the steadier figures."
    echo
    echo "## Controller step, in process"
    echo
    echo '`cargo bench -p zmpc-control --bench step`: each scenario is run closed loop once (nonlinear plant, 150 samples, 1 m step at t = 1 s, Np = 20, Nc = 3, Ts = 0.1 s, rw = 0.001); the benchmark replays its measurements into a fresh controller, timing each step, and solves the identical QPs with Clarabel 0.11 (set up once, then `update_q`/`update_b`/`solve`). "active set" rows use `"solver": {"kind": "active_set"}`, the others Hildreth.'
    echo
    sed -n '/^| scenario/,$p' "$work/bench.txt"
    echo
    echo "## Nonlinear MPC, in process"
    echo
    echo "$NONLINEAR_METHOD"
    echo
    sed -n '/^| phase/,$p' "$work/nonlinear.txt"
    echo
    echo "## Networked round trip"
    echo
    echo "\`zmpc-load run --sessions N --rate HZ --duration $seconds --mode MODE --baseline --server-pid PID [--low-latency]\` against \`zmpc-server --recording-seconds 10 [--low-latency]\`: one process runs N simulated carts on sessions \`load-{i}\` (the paper's cart sampled at HZ with a 2 s horizon: np = 2 s / ts, nc = max(3, 0.1 s / ts)), ticks spread over the period, the first once the server has taken in every cart's link; the server runs as its own process with its embedded router on TCP loopback. A deadline miss is a sample without a command within 0.5·ts. The baseline is the identical traffic (same N, rate, payload sizes) against \`zmpc-load echo\`, a zenoh peer that answers with a canned Command and no controller. Ratios are server / baseline. Server handling is the server's own time per step, from the message's arrival in its zenoh callback to the reply handed to zenoh (decode, seq rules, solve, encode, send), the mean of \`zmpc_step_handling_seconds\` at \`GET /metrics\` after the run; solve is the mean of \`zmpc_solve_seconds\`. CPU is the server process over the run (% of one core); memory its RSS before configuring the sessions → at the end."
    echo
    echo "| sessions | rate Hz | mode | transport | p50 µs | p90 µs | p99 µs | max µs | misses / samples | baseline p50 µs | baseline p99 µs | ratio p50 | ratio p99 | server handling mean µs | of which solve mean µs | server CPU % | server RSS MiB |"
    echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    cat "$rows"
    echo
    cat "$work/first-build.md"
    echo
    echo "What these figures say, and the figures of the other benchmark scripts (the A/B of two commits, the"
    echo "server's CPU at saturation, the cluster, the dashboard, the recording, the Python client): [benchmarks-analysis.md](benchmarks-analysis.md)."
} > "$out"
echo "wrote $out" >&2
