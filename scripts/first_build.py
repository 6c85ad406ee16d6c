#!/usr/bin/env python3
"""What cargo compiles for the README's two commands, read from cargo's own JSON messages.

Two uses (scripts/first-build.sh is the entry point):

- `first_build.py check`: in a tree whose test build (`cargo build --workspace --release
  --locked --all-targets`) has just run, the demo's build (`-p zmpc-server --bin
  zmpc-server`, what `cargo run --release -p zmpc-server -- --demo` builds) and the failover
  drills' build (`-p zmpc-tests --test integration`) must compile nothing: every unit of
  theirs is one the test build made. A unit that is not means a dependency resolves other
  features in one build than in the other, and a newcomer compiles it, and every crate above
  it, twice. tests/run.sh runs it after its build step.
- `first_build.py units DEMO.json TEST.json`: given the messages of the demo's build and of
  the test build after it, prints which dependencies the test build compiled: the crates
  only the tests use (expected), and any crate the demo had already built (none expected).

A unit is identified by the files it wrote (their names carry cargo's hash of the package,
its features, its profile and its dependencies), so two builds share a unit exactly when
they name the same file.
"""

import json
import subprocess
import sys

DEMO_BUILD = ["-p", "zmpc-server", "--bin", "zmpc-server"]
DRILLS_BUILD = ["-p", "zmpc-tests", "--test", "integration"]


def artifacts(lines):
    """The compiler-artifact messages of a `cargo build --message-format=json` run."""
    for line in lines:
        line = line.strip()
        if not line.startswith("{"):
            continue
        message = json.loads(line)
        if message.get("reason") == "compiler-artifact":
            yield message


def package_name(package_id):
    # "registry+https://…#zenoh@1.10.2" or "path+file:///…/server#zmpc-server@0.1.0"
    return package_id.rsplit("#", 1)[-1]


def is_workspace_member(package_id):
    return package_id.startswith("path+")


def cargo_build(arguments):
    command = ["cargo", "build", "--release", "--locked", "--message-format=json", *arguments]
    result = subprocess.run(command, stdout=subprocess.PIPE, text=True, check=True)
    return list(artifacts(result.stdout.splitlines()))


def check():
    failures = []
    for name, arguments in (("the demo's build", DEMO_BUILD), ("the drills' build", DRILLS_BUILD)):
        built = [message for message in cargo_build(arguments) if not message["fresh"]]
        if built:
            units = ", ".join(sorted({package_name(message["package_id"]) for message in built}))
            failures.append(f"{name} compiled {len(built)} units again after the test build: {units}")
        else:
            print(f"{name} ({' '.join(arguments)}): every unit is the test build's")
    for failure in failures:
        print(failure, file=sys.stderr)
    if failures:
        print("A dependency resolves other features there than in `--workspace --all-targets`: name those "
              "features in the root Cargo.toml (docs/benchmarks.md, \"The first build\").", file=sys.stderr)
        return 1
    return 0


def units(demo_path, test_path):
    demo = list(artifacts(open(demo_path)))
    test = list(artifacts(open(test_path)))
    demo_files = {path for message in demo for path in message["filenames"]}
    demo_packages = {message["package_id"] for message in demo}
    compiled = [message for message in test if not set(message["filenames"]) & demo_files]
    dependencies = [message for message in compiled if not is_workspace_member(message["package_id"])]
    again = sorted({package_name(m["package_id"]) for m in dependencies if m["package_id"] in demo_packages})
    test_only = sorted({package_name(m["package_id"]) for m in dependencies if m["package_id"] not in demo_packages})
    members = sorted({package_name(m["package_id"]) for m in compiled if is_workspace_member(m["package_id"])})
    report = {
        "demo_units": len(demo),
        "test_build_units": len(test),
        "test_build_compiled": len(compiled),
        "workspace_crates_compiled": members,
        "test_only_dependencies_compiled": test_only,
        "demo_dependencies_compiled_again": again,
    }
    print(json.dumps(report, indent=1))
    return 1 if again else 0


def main():
    if sys.argv[1:2] == ["check"]:
        return check()
    if sys.argv[1:2] == ["units"] and len(sys.argv) == 4:
        return units(sys.argv[2], sys.argv[3])
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
