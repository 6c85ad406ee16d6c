#!/usr/bin/env bash
# Server CPU per step at saturation (docs/benchmarks-analysis.md): the step rate one server core
# sustains with p99 under 2 ms, the loader on the other core, for the paper's session
# and the 4×4 MIMO session, with 1, 100 and 1000 sessions (scripts/saturation.py says
# how). Prints a markdown table.
#
#   scripts/saturation.sh [--seconds 5] [--sessions 1 100 1000]
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked --bin zmpc-server --bin zmpc-load >&2
exec python3 scripts/saturation.py "$@"
