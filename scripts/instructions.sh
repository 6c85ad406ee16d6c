#!/usr/bin/env bash
# Counts the instructions a streamed step costs HEAD (default: the commit checked out) and
# BASE, each commit's server under callgrind with the same carts, in the steady state;
# prints a markdown table per part of the step (scripts/instructions.py says how;
# docs/benchmarks-analysis.md, "What a step costs in instructions", how to read it).
# Needs valgrind.
#
#   scripts/instructions.sh BASE [HEAD] [--sessions 10] [--rate 20] [--warm 12] [--window 10]
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 scripts/instructions.py "$@"
