#!/usr/bin/env bash
# The dashboard's cost to the control path (docs/benchmarks-analysis.md): one zmpc-server under
# CARTS carts at RATE Hz (zmpc-load, stream mode), with no dashboard open and with three,
# in alternating rounds of one invocation (none, three, none, three, …). A dashboard
# here is the traffic the page makes (scripts/dashboard_load.py, one process for all):
# one live view (SSE, ten events a second) of a cart's session, and the session list
# and that session's status polled each second. Reports, for each round, the carts'
# round trip and deadline misses, the server's CPU and its own handling time of a step
# (zmpc_step_handling_seconds over the round), and the medians of each kind with
# ratios against no dashboard. Prints the markdown tables.
#
#   scripts/dashboard-bench.sh [CARTS] [RATE] [SECONDS] [ROUNDS]   (default 100 100 20 4)
set -euo pipefail
cd "$(dirname "$0")/.."
carts="${1:-100}"
rate="${2:-100}"
seconds="${3:-20}"
rounds="${4:-4}"
source scripts/bench-prelude.sh
zenoh_port=$(port)
http_port=$(port)
api="http://127.0.0.1:$http_port/api/v1"
RUST_LOG=warn "$bin/zmpc-server" --listen "tcp/127.0.0.1:$zenoh_port" --http "127.0.0.1:$http_port" \
    --data-dir "$work/data" < /dev/null 2> "$work/server.log" &
server=$!
pids+=("$server")
for _ in $(seq 100); do curl -sf "http://127.0.0.1:$http_port/healthz" > /dev/null && break; sleep 0.1; done

# The sessions' handling-time histogram, for its change over a round.
scrape() { curl -sf "http://127.0.0.1:$http_port/metrics" | grep '^zmpc_step_handling_seconds' > "$1"; }

echo "| round | dashboards | p50 µs | p99 µs | misses / samples | server CPU % | server handling mean µs | handled over 50 µs | live events |" > "$work/rounds.md"
echo "|---|---|---|---|---|---|---|---|---|" >> "$work/rounds.md"
for round in $(seq "$rounds"); do
    open=$(( (round + 1) % 2 * 3 ))
    viewer=""
    if [ "$open" -gt 0 ]; then
        # The viewers wait for the carts' sessions, which zmpc-load creates.
        (
            for i in $(seq 0 $((open - 1))); do
                until curl -sf "$api/sessions/load-$i" > /dev/null; do sleep 0.05; done
            done
            exec python3 scripts/dashboard_load.py "127.0.0.1:$http_port" $(seq -f "load-%g" 0 $((open - 1)))
        ) > "$work/events-$round.txt" &
        viewer=$!
    fi
    scrape "$work/before-$round.txt"
    "$bin/zmpc-load" run --connect "tcp/127.0.0.1:$zenoh_port" --sessions "$carts" --rate "$rate" \
        --duration "$seconds" --mode stream --server-pid "$server" --json < /dev/null \
        | grep '^json ' | cut -c6- > "$work/run-$round.json"
    scrape "$work/after-$round.txt"
    if [ -n "$viewer" ]; then
        pkill -TERM -P "$viewer" 2>/dev/null || true
        kill -TERM "$viewer" 2>/dev/null || true
        wait "$viewer" 2>/dev/null || true
    fi
    python3 - "$work" "$round" "$open" >> "$work/rounds.md" <<'PY'
import json, sys
work, round_, open_ = sys.argv[1], sys.argv[2], int(sys.argv[3])
run = json.load(open(f"{work}/run-{round_}.json"))["server"]
sys.path.insert(0, "scripts")
from handling import handling
mean_us, over_50 = handling(f"{work}/before-{round_}.txt", f"{work}/after-{round_}.txt")
try:
    events = int(open(f"{work}/events-{round_}.txt").read().split()[0])
except (FileNotFoundError, IndexError):
    events = 0
rt = run["round_trip_us"]
print(f"| {round_} | {open_} | {rt['p50']:.0f} | {rt['p99']:.0f} | {run['deadline_misses']} / {run['sent']} "
      f"| {run['server_cpu_percent']:.1f} | {mean_us:.1f} | {over_50:.2f} % | {events} |")
PY
done
cat "$work/rounds.md"
echo
python3 - "$work" "$rounds" <<'PY'
import glob, json, statistics, sys
work, rounds = sys.argv[1], int(sys.argv[2])
kinds = {0: [], 3: []}
for round_ in range(1, rounds + 1):
    run = json.load(open(f"{work}/run-{round_}.json"))["server"]
    kinds[(round_ + 1) % 2 * 3].append(run)
print("| dashboards | rounds | median p50 µs | median p99 µs | median server CPU % | ratio p50 | ratio p99 | ratio CPU |")
print("|---|---|---|---|---|---|---|---|")
base = None
for open_ in (0, 3):
    runs = kinds[open_]
    if not runs:
        continue
    p50 = statistics.median(r["round_trip_us"]["p50"] for r in runs)
    p99 = statistics.median(r["round_trip_us"]["p99"] for r in runs)
    cpu = statistics.median(r["server_cpu_percent"] for r in runs)
    base = base or (p50, p99, cpu)
    print(f"| {open_} | {len(runs)} | {p50:.0f} | {p99:.0f} | {cpu:.1f} | {p50 / base[0]:.2f}× | {p99 / base[1]:.2f}× | {cpu / base[2]:.2f}× |")
PY
