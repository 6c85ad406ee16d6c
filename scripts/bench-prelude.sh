# Sourced by the benchmark scripts, from the repository's root: a scratch directory
# $work; on exit the processes in $pids (and their children) are stopped and $work is
# removed; the release binaries are built, in $bin; port prints a free loopback port.
work="$(mktemp -d)"
pids=()
cleanup() {
    for pid in "${pids[@]}"; do pkill -P "$pid" 2>/dev/null || true; kill "$pid" 2>/dev/null || true; done
    rm -rf "$work"
}
trap cleanup EXIT

cargo build --workspace --release --locked >&2
bin=target/release
port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
