#!/usr/bin/env bash
# The project's whole test suite, as run by CI (.ci/run) and named in the README.
#
# One cargo profile (release) serves the tests, the binaries and the benchmarks, so
# every dependency is compiled once; `--all-targets` builds the benchmarks too.
set -euo pipefail
cd "$(dirname "$0")/.."

# Each step's wall time, printed at the end (scripts/first-build.sh reads them).
step_names=()
step_seconds=()
step_name=""
step_started=$SECONDS
end_step() {
    if [ -n "$step_name" ]; then
        step_names+=("$step_name")
        step_seconds+=("$((SECONDS - step_started))")
    fi
    step_name=""
}
step() {
    end_step
    step_name="$1"
    step_started=$SECONDS
    echo "== $1"
}
print_step_times() {
    end_step
    echo "== step times (s)"
    for i in "${!step_names[@]}"; do
        printf '%6d  %s\n' "${step_seconds[$i]}" "${step_names[$i]}"
    done
    printf '%6d  total\n' "$SECONDS"
}
trap print_step_times EXIT

step "formatting"
cargo fmt --all -- --check

step "clippy (every target, warnings are errors)"
cargo clippy --workspace --all-targets --release --locked -- -D warnings

step "API docs of every crate (warnings, broken links included, are errors)"
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps --release --locked

step "Python environment: the reference derivations (numpy, scipy, quadprog, casadi) and the zmpc package"
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/pip install --quiet --disable-pip-version-check -r tests/reference/requirements.txt
.venv/bin/pip install --quiet --disable-pip-version-check "./client/python[test]"

step "the committed reference numbers are what the numpy derivations give (tests/reference/README.md)"
for derivation in derive_reference derive_mimo derive_estimation derive_nonlinear_estimation; do
    .venv/bin/python "tests/reference/$derivation.py" --check
    # Inputs a few ulps off, as another CPU's rounding is, still pass; a real change fails.
    .venv/bin/python "tests/reference/$derivation.py" --check --perturb 1e-15
    if .venv/bin/python "tests/reference/$derivation.py" --check --perturb 1e-7 >/dev/null 2>&1; then
        echo "$derivation.py --check passes inputs changed by 1e-7: its tolerances are too loose" >&2
        exit 1
    fi
done
# The nonlinear program solved by IPOPT (CasADi): converged to tol 1e-12, its numbers are
# compared at 1e-7; it has no --perturb inputs (tests/reference/README.md).
.venv/bin/python tests/reference/derive_nonlinear.py --check
.venv/bin/python tests/reference/derive_path.py --check
.venv/bin/python tests/reference/derive_double_pendulum.py --check
# The model plants' values and Jacobians (CasADi), compared at DIRECT.
.venv/bin/python tests/reference/derive_models.py --check

step "build every target once (release profile; the process tests start the binaries)"
# --all-targets unifies the features of dev-dependencies into the binaries' build, so the
# tests, the binaries and the benchmarks share one set of compiled dependencies.
cargo build --workspace --release --locked --all-targets
# The README's first command and the drills below build exactly these units: a dependency
# resolving other features there would be compiled twice (docs/benchmarks.md, "The first build").
scripts/first-build.sh --check

step "cargo tests (release profile)"
# The failover drills bound how many samples a cart misses when a server is killed
# (at 50 Hz, 5 on an idle machine and 10 with one core busy): a latency of the cluster,
# which the other tests beside them on the 2 cores would measure instead. They run on
# their own after the rest, one after the other.
drills=(cluster::failover_drill_thirty_agents_at_50_hz cluster::failover_drill_with_one_core_busy)
cargo test --workspace --release --locked -- --skip "${drills[0]}" --skip "${drills[1]}"
step "the failover drills, alone"
cargo test --release --locked -p zmpc-tests --test integration -- --exact --test-threads 1 "${drills[@]}"

step "the dashboard in a real browser (Debian's Chromium, headless, driven by playwright-core)"
(cd tests/browser && npm ci --no-audit --no-fund --silent)
(cd tests/browser && npm test)

step "Python client against the real server (pytest)"
status=0
.venv/bin/python -m pytest client/python/tests -q -p no:cacheprovider || status=$?
if [ "$status" -eq 5 ]; then
    echo "pytest collected no tests: that is a failure" >&2
    exit 1
elif [ "$status" -ne 0 ]; then
    exit "$status"
fi

