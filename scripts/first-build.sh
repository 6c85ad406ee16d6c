#!/usr/bin/env bash
# The newcomer's first command, timed: a fresh clone of HEAD with an empty target
# directory builds what `cargo run --release -p zmpc-server -- --demo` builds (the
# server's binary, default features), with `--timings`. Prints a Markdown section:
# the wall time, the CPU time, and the ten units that took longest. The crates come
# from cargo's local cache, as on any machine that has fetched them once; the build
# itself runs nothing else beside it.
#
#   scripts/first-build.sh            (scripts/bench-report.sh calls it first)
set -euo pipefail
cd "$(dirname "$0")/.."
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

git clone --quiet --no-local . "$work/zmpc"
git -C "$work/zmpc" checkout --quiet "$(git rev-parse HEAD)"
cargo fetch --locked --manifest-path "$work/zmpc/Cargo.toml" > /dev/null 2>&1
TIMEFORMAT='%R %U %S'
{ time (cd "$work/zmpc" && cargo build --release --locked --offline -p zmpc-server --bin zmpc-server --timings \
    > "$work/build.log" 2>&1); } 2> "$work/time.txt"
python3 - "$work/time.txt" "$work/zmpc/target/cargo-timings/cargo-timing.html" <<'PY'
import json, re, sys
wall, user, system = (float(v) for v in open(sys.argv[1]).read().split()[-3:])
html = open(sys.argv[2]).read()
units = json.loads(re.search(r"const UNIT_DATA = (\[.*?\]);\n", html, re.S).group(1))
units.sort(key=lambda unit: -unit["duration"])
print("## The first build")
print()
print("`scripts/first-build.sh`: a fresh clone with an empty `target/` builds what the README's first command, "
      "`cargo run --release -p zmpc-server -- --demo`, builds (`cargo build --release -p zmpc-server --bin zmpc-server "
      "--timings`), with nothing else running.")
print()
print(f"- wall time **{wall / 60:.1f} min** ({wall:.0f} s), CPU {(user + system) / 60:.1f} min, "
      f"{len(units)} units;")
print("- the ten longest units (a unit's time is its own, spent in parallel with others on 2 cores):")
print()
print("| unit | s | share of CPU |")
print("|---|---|---|")
for unit in units[:10]:
    target = unit.get("target", "").strip()
    name = f"{unit['name']} {unit['version']}" + (f" ({target})" if target else "")
    print(f"| {name} | {unit['duration']:.0f} | {100 * unit['duration'] / (user + system):.0f} % |")
PY
