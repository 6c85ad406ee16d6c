"""The server's own handling time of a step over a stretch of a benchmark: the change
of `zmpc_step_handling_seconds` between two scrapes of `GET /metrics` (its lines only),
as scripts/dashboard-bench.sh and scripts/recording-cost.sh report it."""

METRIC = "zmpc_step_handling_seconds"


def _read(path):
    values = {}
    for line in open(path):
        name, value = line.rsplit(" ", 1)
        values[name] = float(value)
    return values


def handling(before_path, after_path):
    """(mean µs, % of steps over 50 µs) between the two scrapes."""
    before, after = _read(before_path), _read(after_path)
    delta = {name: after[name] - before.get(name, 0.0) for name in after}
    count = delta[f"{METRIC}_count"]
    mean_us = 1e6 * delta[f"{METRIC}_sum"] / max(count, 1)
    over_50 = 100 * (count - delta[f'{METRIC}_bucket{{le="5e-05"}}']) / max(count, 1)
    return mean_us, over_50
