#!/usr/bin/env bash
# What the recording costs a step (docs/benchmarks-analysis.md): two zmpc-servers, one with
# --recording-seconds 0 and one with the default 60 s, each in turn under CARTS carts
# at RATE Hz (zmpc-load, stream mode), in alternating rounds of one invocation.
# Reports the carts' round trip, the server's CPU and its own handling time of a step
# (zmpc_step_handling_seconds over the round). Prints the markdown table.
#
#   scripts/recording-cost.sh [CARTS] [RATE] [SECONDS] [ROUNDS]   (default 100 100 20 6)
set -euo pipefail
cd "$(dirname "$0")/.."
carts="${1:-100}"
rate="${2:-100}"
seconds="${3:-20}"
rounds="${4:-6}"
source scripts/bench-prelude.sh
declare -A zenoh http server
for span in 0 60; do
    zenoh[$span]=$(port)
    http[$span]=$(port)
    RUST_LOG=warn "$bin/zmpc-server" --listen "tcp/127.0.0.1:${zenoh[$span]}" --http "127.0.0.1:${http[$span]}" \
        --data-dir "$work/data-$span" --recording-seconds "$span" < /dev/null 2> "$work/server-$span.log" &
    server[$span]=$!
    pids+=($!)
    for _ in $(seq 100); do curl -sf "http://127.0.0.1:${http[$span]}/healthz" > /dev/null && break; sleep 0.1; done
done
scrape() { curl -sf "http://127.0.0.1:$1/metrics" | grep '^zmpc_step_handling_seconds' > "$2"; }

echo "| round | recording | p50 µs | p99 µs | misses / samples | server CPU % | server handling mean µs | handled over 50 µs |"
echo "|---|---|---|---|---|---|---|---|"
for round in $(seq "$rounds"); do
    span=$(( round % 2 == 1 ? 0 : 60 ))
    scrape "${http[$span]}" "$work/before.txt"
    "$bin/zmpc-load" run --connect "tcp/127.0.0.1:${zenoh[$span]}" --sessions "$carts" --rate "$rate" \
        --duration "$seconds" --mode stream --server-pid "${server[$span]}" --json < /dev/null \
        | grep '^json ' | cut -c6- > "$work/run.json"
    scrape "${http[$span]}" "$work/after.txt"
    python3 - "$work" "$round" "$span" <<'PY'
import json, sys
work, round_, span = sys.argv[1], sys.argv[2], int(sys.argv[3])
run = json.load(open(f"{work}/run.json"))["server"]
sys.path.insert(0, "scripts")
from handling import handling
mean_us, over = handling(f"{work}/before.txt", f"{work}/after.txt")
rt = run["round_trip_us"]
label = "off" if span == 0 else f"{span} s"
print(f"| {round_} | {label} | {rt['p50']:.0f} | {rt['p99']:.0f} | {run['deadline_misses']} / {run['sent']} "
      f"| {run['server_cpu_percent']:.1f} | {mean_us:.1f} | {over:.2f} % |")
PY
done
