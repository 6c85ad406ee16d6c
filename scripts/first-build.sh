#!/usr/bin/env bash
# The newcomer's two commands, timed on a fresh clone of HEAD with an empty target
# directory. The crates come from cargo's local cache, as on any machine that has fetched
# them once; nothing else should run beside it.
#
#   scripts/first-build.sh           the first command's build (`cargo build --release -p
#                                    zmpc-server --bin zmpc-server --timings`, what `cargo run
#                                    --release -p zmpc-server -- --demo` builds): wall and CPU
#                                    time and the ten longest units (bench-report.sh calls it)
#   scripts/first-build.sh --full    then the demo itself, then the second command
#                                    (tests/run.sh) with each of its steps' times and which
#                                    dependencies it compiled (scripts/first_build.py), then
#                                    the second command once more
#   scripts/first-build.sh --check   in this tree, after the test build: the demo's and the
#                                    drills' builds compile nothing (tests/run.sh runs it)
#
# Prints a Markdown section for docs/benchmarks.md, "The first build".
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${1:-}" = "--check" ]; then
    exec python3 scripts/first_build.py check
fi
full=0
[ "${1:-}" = "--full" ] && full=1
here="$PWD"
# FIRST_BUILD_DIR keeps the clone and its target directory there instead of a temporary one.
if [ -n "${FIRST_BUILD_DIR:-}" ]; then
    work="$FIRST_BUILD_DIR"
    mkdir -p "$work"
else
    work="$(mktemp -d)"
    trap 'rm -rf "$work"' EXIT
fi

git clone --quiet --no-local . "$work/zmpc"
git -C "$work/zmpc" checkout --quiet "$(git rev-parse HEAD)"
cargo fetch --locked --manifest-path "$work/zmpc/Cargo.toml" > /dev/null 2>&1
TIMEFORMAT='%R %U %S'
{ time (cd "$work/zmpc" && cargo build --release --locked --offline -p zmpc-server --bin zmpc-server --timings \
    --message-format=json > "$work/demo-build.json" 2> "$work/build.log"); } 2> "$work/time.txt"
if [ "$full" = 1 ]; then
    { time (cd "$work/zmpc" && cargo run --release --locked --offline -p zmpc-server -- --demo \
        > "$work/demo.log" 2>&1); } 2> "$work/demo-time.txt"
    { time (cd "$work/zmpc" && { status=0; tests/run.sh > "$work/tests-1.log" 2>&1 || status=$?; echo "$status" > "$work/tests-1.rc"; }); } \
        2> "$work/tests-1-time.txt"
    (cd "$work/zmpc" && cargo build --workspace --release --locked --offline --all-targets \
        --message-format=json > "$work/test-build.json" 2> /dev/null)
    python3 "$here/scripts/first_build.py" units "$work/demo-build.json" "$work/test-build.json" \
        > "$work/units.json" || true
    { time (cd "$work/zmpc" && { status=0; tests/run.sh > "$work/tests-2.log" 2>&1 || status=$?; echo "$status" > "$work/tests-2.rc"; }); } \
        2> "$work/tests-2-time.txt"
fi
python3 - "$work" "$full" <<'PY'
import json, os, re, sys
work, full = sys.argv[1], sys.argv[2] == "1"
def times(name):
    return [float(v) for v in open(os.path.join(work, name)).read().split()[-3:]]
wall, user, system = times("time.txt")
html = open(os.path.join(work, "zmpc/target/cargo-timings/cargo-timing.html")).read()
units = json.loads(re.search(r"const UNIT_DATA = (\[.*?\]);\n", html, re.S).group(1))
units.sort(key=lambda unit: -unit["duration"])
print("## The first build")
print()
print("`scripts/first-build.sh" + (" --full" if full else "") + "`: a fresh clone with an empty `target/` builds what the README's first command, "
      "`cargo run --release -p zmpc-server -- --demo`, builds (`cargo build --release -p zmpc-server --bin zmpc-server "
      "--timings`), with nothing else running.")
print()
print(f"- build: wall time **{wall / 60:.1f} min** ({wall:.0f} s), CPU {(user + system) / 60:.1f} min, "
      f"{len(units)} units;")
if full:
    demo_wall = times("demo-time.txt")[0]
    print(f"- the first command, build and demo: **{(wall + demo_wall) / 60:.1f} min** (the demo itself {demo_wall:.0f} s);")
    for run, label in ((1, "the second command, `tests/run.sh`, right after it"), (2, "the second command run again")):
        run_wall = times(f"tests-{run}-time.txt")[0]
        status = open(os.path.join(work, f"tests-{run}.rc")).read().strip()
        ok = "passed" if status == "0" else f"failed, exit {status}"
        print(f"- {label}: **{run_wall / 60:.1f} min** ({run_wall:.0f} s, {ok});")
    report = json.load(open(os.path.join(work, "units.json")))
    print(f"- what the test build compiled after the demo's: {report['test_build_compiled']} of its "
          f"{report['test_build_units']} units: zmpc's own crates ({', '.join(report['workspace_crates_compiled'])}), "
          f"the {len(report['test_only_dependencies_compiled'])} crates only the tests use "
          f"({', '.join(report['test_only_dependencies_compiled'])}), and "
          f"**{len(report['demo_dependencies_compiled_again'])}** of the demo's dependencies again"
          + (f" ({', '.join(report['demo_dependencies_compiled_again'])})" if report['demo_dependencies_compiled_again'] else "") + ".")
    print()
    print("Each step of `tests/run.sh`, right after the demo and run again (s):")
    print()
    print("| step | after the demo | again |")
    print("|---|---|---|")
    steps = []
    for run in (1, 2):
        log = open(os.path.join(work, f"tests-{run}.log")).read()
        table = log.split("== step times (s)\n")[-1]
        steps.append([(line[8:], int(line[:6])) for line in table.splitlines() if re.match(r"^\s*\d+  ", line)])
    again = dict(steps[1])
    for name, seconds in steps[0]:
        print(f"| {name} | {seconds} | {again.get(name, '–')} |")
print()
print("The ten longest units of the first build (a unit's time is its own, spent in parallel with others on 2 cores):")
print()
print("| unit | s | share of CPU |")
print("|---|---|---|")
for unit in units[:10]:
    target = unit.get("target", "").strip()
    name = f"{unit['name']} {unit['version']}" + (f" ({target})" if target else "")
    print(f"| {name} | {unit['duration']:.0f} | {100 * unit['duration'] / (user + system):.0f} % |")
PY
