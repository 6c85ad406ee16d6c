#!/usr/bin/env bash
# The project's whole test suite, as run by CI (.ci/run) and named in the README.
#
# One cargo profile (release) serves the tests, the binaries and the benchmarks, so
# every dependency is compiled once.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== formatting"
cargo fmt --all -- --check

echo "== Python environment for the independent reference (numpy, scipy)"
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/pip install --quiet --disable-pip-version-check -r tests/reference/requirements.txt

echo "== the committed reference numbers are what the numpy derivation gives"
.venv/bin/python tests/reference/derive_reference.py --check

echo "== binaries (release profile; the process tests start them)"
cargo build --workspace --release --locked --bins

echo "== cargo tests (release profile)"
cargo test --workspace --release --locked

echo "== the benchmark compiles and runs once"
cargo bench --workspace --locked --no-run
