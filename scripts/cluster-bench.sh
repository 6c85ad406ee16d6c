#!/usr/bin/env bash
# The cluster's scale table of docs/benchmarks-analysis.md: 1, 2 and 3 zmpc-servers in client
# mode behind one zmpc-router (deploy/cluster's configuration), each under the same
# load from one zmpc-load process (CARTS carts at RATE Hz, streamed or by step query
# through the router). Reports how the sessions spread (owners per server), the
# Measurements and step queries each server received (its `zmpc_zenoh_received_total`)
# and the CPU each spent, the round trip, and the servers' CPU per round trip, with
# ratios against the 1-server run of the same invocation. Prints the markdown table on
# stdout.
#
#   scripts/cluster-bench.sh [CARTS] [RATE] [SECONDS] [MODE]      (default 30 100 10 stream)
set -euo pipefail
cd "$(dirname "$0")/.."
carts="${1:-30}"
rate="${2:-100}"
seconds="${3:-10}"
mode="${4:-stream}"
source scripts/bench-prelude.sh
# utime + stime of a process, in clock ticks.
ticks() { awk '{print $14 + $15}' "/proc/$1/stat"; }

echo "| servers | sessions owned per server | messages received per server | CPU % per server | p50 µs | p99 µs | misses / samples | ratio p50 | ratio p99 | servers' CPU % (sum) | server CPU µs per round trip |"
echo "|---|---|---|---|---|---|---|---|---|---|---|"
base_p50=""
base_p99=""
for servers in 1 2 3; do
    pids=()
    router_port=$(port)
    RUST_LOG=warn "$bin/zmpc-router" --config deploy/cluster/router-a.json5 --listen "tcp/127.0.0.1:$router_port" \
        --zenoh-cfg "connect/endpoints:[]" < /dev/null 2> "$work/router.log" &
    pids+=($!)
    sleep 0.5
    server_pids=()
    http_ports=()
    for i in $(seq "$servers"); do
        hport=$(port)
        http_ports+=("$hport")
        RUST_LOG=warn "$bin/zmpc-server" --zenoh-config deploy/cluster/server.json5 --connect "tcp/127.0.0.1:$router_port" \
            --http "127.0.0.1:$hport" --data-dir "$work/data-$servers-$i" < /dev/null 2> "$work/server-$i.log" &
        server_pids+=($!)
        pids+=($!)
        for _ in $(seq 100); do curl -sf "127.0.0.1:$hport/healthz" > /dev/null && break; sleep 0.1; done
    done
    for _ in $(seq 100); do
        seen=$(curl -sf "127.0.0.1:${http_ports[0]}/api/v1/cluster" | python3 -c 'import json,sys; print(len(json.load(sys.stdin)["servers"]))')
        [ "$seen" = "$servers" ] && break
        sleep 0.1
    done
    before=()
    for pid in "${server_pids[@]}"; do before+=("$(ticks "$pid")"); done
    started=$(date +%s.%N)
    "$bin/zmpc-load" run --connect "tcp/127.0.0.1:$router_port" --sessions "$carts" --rate "$rate" \
        --duration "$seconds" --mode "$mode" --json < /dev/null | grep '^json ' | cut -c6- > "$work/run.json"
    ended=$(date +%s.%N)
    spent=()
    for i in "${!server_pids[@]}"; do spent+=($(($(ticks "${server_pids[$i]}") - before[i]))); done
    for i in "${!http_ports[@]}"; do
        curl -sf "127.0.0.1:${http_ports[$i]}/api/v1/cluster" > "$work/cluster-$i.json"
        curl -sf "127.0.0.1:${http_ports[$i]}/metrics" > "$work/metrics-$i.txt"
    done
    for pid in "${server_pids[@]}"; do kill -TERM "$pid"; wait "$pid" || true; done
    kill -TERM "${pids[0]}"; wait "${pids[0]}" || true
    row=$(python3 - "$work" "$servers" "${spent[*]}" "$(getconf CLK_TCK)" \
        "$started" "$ended" "$base_p50" "$base_p99" <<'PY'
import json, re, sys
work, servers, spent, hz = sys.argv[1], int(sys.argv[2]), [int(t) for t in sys.argv[3].split()], int(sys.argv[4])
run = json.load(open(f"{work}/run.json"))["server"]
wall = float(sys.argv[6]) - float(sys.argv[5])
base_p50, base_p99 = (float(v) if v else None for v in sys.argv[7:9])
owned, received = [], []
for i in range(servers):
    view = json.load(open(f"{work}/cluster-{i}.json"))
    owned.append(next(s["sessions"] for s in view["servers"] if s["id"] == view["self"]))
    text = open(f"{work}/metrics-{i}.txt").read()
    received.append(sum(int(n) for n in re.findall(r'^zmpc_zenoh_received_total\{[^}]*\} (\d+)$', text, re.M)))
cpu = [100 * ticks / hz / wall for ticks in spent]
cpu_s = sum(spent) / hz
p50, p99 = run["round_trip_us"]["p50"], run["round_trip_us"]["p99"]
ratio = lambda a, b: "1.00×" if b is None else f"{a / b:.2f}×"
per_trip = 1e6 * cpu_s / max(run["answered"], 1)
joined = lambda values, form: " / ".join(form.format(v) for v in values)
print(f"{p50} {p99}|| {servers} | {joined(owned, '{}')} | {joined(received, '{}')} | {joined(cpu, '{:.0f}')} "
      f"| {p50:.0f} | {p99:.0f} | {run['deadline_misses']} / {run['sent']} "
      f"| {ratio(p50, base_p50)} | {ratio(p99, base_p99)} | {100 * cpu_s / wall:.0f} | {per_trip:.0f} |")
PY
)
    if [ -z "$base_p50" ]; then
        base_p50=$(echo "$row" | cut -d' ' -f1)
        base_p99=$(echo "$row" | cut -d' ' -f2 | cut -d'|' -f1)
    fi
    echo "|${row#*||}"
done
