#!/usr/bin/env bash
# The Python client against raw eclipse-zenoh and OpEn's TCP solver server, in one run
# (scripts/python-bench.py). Builds the release binaries and a virtual environment,
# target/pybench-venv, with the zmpc package, the reference's numpy and scipy, and
# opengen 0.11 (whose generated server is built under target/open-bench).
#
#   scripts/python-bench.sh [--rounds 3] [--samples 2000] [--paced 300] [--write]
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p zmpc-server -p zmpc-tools
venv=target/pybench-venv
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check -r tests/reference/requirements.txt \
    "opengen==0.11.0" ./client/python
exec "$venv/bin/python" scripts/python-bench.py "$@"
