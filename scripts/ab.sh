#!/usr/bin/env bash
# Measures HEAD (default: the commit checked out) against BASE in one run: both commits'
# servers under one loader in interleaved rounds, and both commits' in-process step
# benchmark; prints a markdown table of medians, ratios HEAD / BASE and spreads
# (scripts/ab.py says how; docs/benchmarks-analysis.md, "Measuring a change", how to read it).
#
#   scripts/ab.sh BASE [HEAD] [--rounds 5] [--seconds 5]
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 scripts/ab.py "$@"
