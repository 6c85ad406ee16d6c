"""How the derivations write their reference files and check them (--check), and the
--perturb test of those checks.

The committed numbers are only as exact as the machine that wrote them: numpy's LAPACK
and BLAS kernels pick their code path by CPU, so a derivation repeated elsewhere
differs in the last bits, more so the deeper and the worse conditioned the computation.
`--check` therefore compares each number with a tolerance of its own, relative to
max(1, |a|, |b|), taken from the table that the derivation passes in. Each table entry
says why its tolerance is what it is (tests/reference/README.md sums them up); a number
no entry names gets DIRECT. Strings, integers and booleans (solver statuses, sweep
counts) are compared exactly: they are outcomes, and the derivations' margins keep them
away from their thresholds.

`--perturb EPS` scales every physical input (Table I, the coupled plant's matrices) by
1 ± EPS, the sign alternating from one input to the next. At EPS = 1e-15, a few units
in the last place, the inputs differ as much as one machine's rounding differs from
another's, and `--check` must still pass; at EPS = 1e-7, a real change of the numbers,
it must fail. tests/run.sh runs both.
"""
import fnmatch
import json
import math
import sys

import numpy as np

# Numbers a few operations deep from exact inputs (F, Phi, the constraint rows, g, the
# covariances' inputs): their rounding error is a few eps times a small condition
# number. Seen across CPUs: at most 3e-16; with --perturb 1e-15: at most 4e-14 (F, the
# 20th power of an unstable Am, amplifies its inputs' change 40 times). 1e-12 leaves a
# margin of 25 over the latter.
DIRECT = 1e-12
# The continuous and discrete models (A, B, Am, Bm): one 2 x 2 solve and one matrix
# exponential. Seen across CPUs: 3e-18; with --perturb 1e-15: 2e-15. The Rust tests
# compare them at 1e-12, so the check is ten times tighter than that.
MODEL = 1e-13
# A number computed through a solve with a matrix of condition number k (a gain, a QP's
# solution, a closed loop driven by them) has a forward error of up to a small multiple
# of k * eps on each machine (Higham, "Accuracy and Stability of Numerical Algorithms",
# ch. 7 and 9: c * n * k * eps with n <= 6 unknowns here); two machines may err in
# opposite directions. The closed loops here are stable or marginal (spectral radius
# <= 1), so a step's error is carried, not amplified: measured with --perturb 1e-15,
# every trajectory differs by at most 1.3 k * eps. SAFETY * k * eps covers both machines
# with a margin of 7 over that.
SAFETY = 10
EPS = float(np.finfo(float).eps)


def through(matrix):
    """The tolerance of the numbers computed through a solve with `matrix`: SAFETY times
    its condition number times eps, and never tighter than DIRECT."""
    return max(DIRECT, SAFETY * float(np.linalg.cond(matrix)) * EPS)


def option(name):
    """The value after `name` on the command line, or None."""
    if name in sys.argv:
        index = sys.argv.index(name)
        if index + 1 < len(sys.argv):
            return sys.argv[index + 1]
        sys.exit(f"{name} needs a value")
    return None


PERTURBATION = float(option("--perturb") or 0.0)


def perturbed(values):
    """`values` (a number, a list or an array) with each entry scaled by 1 ± PERTURBATION,
    alternating the sign; unchanged without --perturb."""
    array = np.array(values, dtype=float)
    signs = np.where(np.arange(array.size) % 2 == 0, 1.0, -1.0).reshape(array.shape)
    scaled = array * (1.0 + PERTURBATION * signs)
    return float(scaled) if np.ndim(values) == 0 else scaled


def tolerance_for(path, tolerances):
    """The first tolerance whose pattern matches `path` (its keys joined by '/', list
    indices left out), or DIRECT."""
    for pattern, tolerance in tolerances:
        if fnmatch.fnmatchcase(path, pattern):
            return tolerance
    return DIRECT


def comparisons(stored, derived, tolerances, path=()):
    """Yields (where, ratio, text) for every compared value: a number's error over its
    tolerance, or infinity for a structural or an exact mismatch (0 where they match)."""
    where = "/".join(str(p) for p in path) or "."
    if isinstance(stored, dict) and isinstance(derived, dict):
        if stored.keys() != derived.keys():
            yield where, math.inf, f"keys {sorted(stored)} vs {sorted(derived)}"
            return
        for key in stored:
            yield from comparisons(stored[key], derived[key], tolerances, path + (key,))
    elif isinstance(stored, list) and isinstance(derived, list):
        if len(stored) != len(derived):
            yield where, math.inf, f"{len(stored)} entries vs {len(derived)}"
            return
        for i, (a, b) in enumerate(zip(stored, derived)):
            yield from comparisons(a, b, tolerances, path + (i,))
    elif (isinstance(stored, float) or isinstance(derived, float)) and is_number(stored) and is_number(derived):
        tolerance = tolerance_for("/".join(str(p) for p in path if not isinstance(p, int)), tolerances)
        error = abs(stored - derived) / max(1.0, abs(stored), abs(derived))
        yield where, error / tolerance, f"{stored!r} vs {derived!r} ({error:.1e}, tolerance {tolerance:.1e})"
    else:
        yield where, 0.0 if stored == derived else math.inf, f"{stored!r} vs {derived!r}"


def is_number(value):
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def write_or_check(out, derived, tolerances=()):
    """Writes the derived numbers to `out`, or with --check fails if it holds others
    beyond `tolerances`, a sequence of (path pattern, relative tolerance)."""
    text = json.dumps(derived, indent=1) + "\n"
    if "--check" not in sys.argv:
        if PERTURBATION:
            sys.exit("--perturb only goes with --check: a perturbed derivation is never committed")
        out.write_text(text)
        print(f"wrote {out}")
        return
    if not out.exists():
        sys.exit(f"{out} is missing: run {sys.argv[0]}")
    compared = list(comparisons(json.loads(out.read_text()), json.loads(text), tolerances))
    stale = [f"{where}: {text}" for where, ratio, text in compared if ratio > 1.0]
    if stale:
        shown = "\n  ".join(stale[:10]) + (f"\n  ... and {len(stale) - 10} more" if len(stale) > 10 else "")
        sys.exit(f"{out} is stale: rerun {sys.argv[0]}\n  {shown}")
    where, ratio, _ = max(compared, key=lambda comparison: comparison[1])
    perturbation = f", inputs perturbed by {PERTURBATION:g}" if PERTURBATION else ""
    print(f"{out.name} is up to date (closest to its tolerance: {where} at {ratio:.2f} of it{perturbation})")
