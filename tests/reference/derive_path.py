#!/usr/bin/env python3
"""Independent derivation of nonlinear path constraints h(x, u): the swing-up NLP of the
cart with two of them, solved by IPOPT.

Run:  python tests/reference/derive_path.py            (rewrites path_reference.json)
      python tests/reference/derive_path.py --check    (fails if the file is stale)

The problem is derive_nonlinear.py's (the paper's cart from equations (5)-(6), RK4 with
4 substeps, Ts 0.05 s, the same weights, |F| <= 40 N and the soft track bound
|x| <= 0.8 m) at a horizon of N = 40, with two soft path constraints, each with one
slack of its own over the horizon priced 1000 eps + 1000 eps^2, as docs/control.md
states them:
- the pendulum's tip over the track, -TIP <= x + l sin(theta) <= TIP at the nodes
  1 ... N (it does not depend on the force);
- the power the force puts in, F * x' <= POWER (and >= -1000) at the nodes 0 ... N-1,
  the node's own velocity and force (it depends on the force).
IPOPT (exact Hessian, tol 1e-12) solves it at every sample of its own closed loop on the
nonlinear plant, warm-started from the previous solution shifted by one sample, from
hanging. The file holds, at the 12 samples 16, 18, ... 38 of the swing-up (the first
seven with a path bound active in the optimum), the state, the guess IPOPT started
from, its first force, cost and slacks; and the closed loop's largest tip excursion and
power beside those of the same loop without the path constraints. The samples before 16
are left out: a full-step Gauss-Newton SQP, the Rust side's converged iteration, falls
into a 2-cycle there on the bilinear power bound (control/tests/path_constraints.rs).
"""
import pathlib
import sys

import casadi as ca
import numpy as np

from derive_nonlinear import PARAMS, PLANT_SUBSTEPS, Q, QN, R, RHO_LINEAR, RHO_QUADRATIC, S0, SUBSTEPS, TS, U_MAX, X_MAX
from derive_nonlinear import dynamics, rk4
from reproducibility import write_or_check

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE / "path_reference.json"

N = 40
TIP = 0.6
POWER, POWER_FLOOR = 40.0, -1000.0
SAMPLES = 60
CHECKS = list(range(16, 40, 2))


def nlp(phi, with_path):
    """The multiple-shooting NLP with the measured state as parameter; w = [S, U, eps]
    with eps = [track, tip, power] slacks."""
    S, U, eps, s0 = ca.SX.sym("S", 4, N + 1), ca.SX.sym("U", N), ca.SX.sym("eps", 3), ca.SX.sym("s0", 4)
    cost, constraints = 0, [S[:, 0] - s0]
    for k in range(N):
        cost += TS * (sum(Q[i] * S[i, k] ** 2 for i in range(4)) + R * U[k] ** 2)
        constraints.append(phi(S[:, k], U[k]) - S[:, k + 1])
    cost += sum(QN[i] * S[i, N] ** 2 for i in range(4))
    cost += sum(RHO_LINEAR * eps[j] + RHO_QUADRATIC * eps[j] ** 2 for j in range(3))
    # Each bound as two rows "value - eps <= upper" and "-value - eps <= -lower".
    rows, upper = [], []

    def bound(values, lower, high, slack):
        for value in values:
            rows.append(value - slack)
            upper.append(high)
        for value in values:
            rows.append(-value - slack)
            upper.append(-lower)

    bound([S[0, k] for k in range(1, N + 1)], -X_MAX, X_MAX, eps[0])
    if with_path:
        tip = [S[0, k] + PARAMS["l"] * ca.sin(S[2, k]) for k in range(1, N + 1)]
        bound(tip, -TIP, TIP, eps[1])
        power = [U[k] * S[1, k] for k in range(N)]
        bound(power, POWER_FLOOR, POWER, eps[2])
    w = ca.vertcat(ca.reshape(S, -1, 1), U, eps)
    g = ca.vertcat(*constraints, *rows)
    solver = ca.nlpsol(
        "path",
        "ipopt",
        {"x": w, "p": s0, "f": cost, "g": g},
        {"ipopt": {"tol": 1e-12, "bound_relax_factor": 0.0, "print_level": 0, "max_iter": 3000, "sb": "yes"}, "print_time": False},
    )
    lbw = [-ca.inf] * (4 * (N + 1)) + [-U_MAX] * N + [0.0] * 3
    ubw = [ca.inf] * (4 * (N + 1)) + [U_MAX] * N + [ca.inf] * 3
    lbg = [0.0] * (4 * (N + 1)) + [-ca.inf] * len(rows)
    ubg = [0.0] * (4 * (N + 1)) + upper
    return solver, (lbw, ubw, lbg, ubg)


def unpack(w):
    w = np.asarray(w).ravel()
    states = w[: 4 * (N + 1)].reshape(N + 1, 4)
    return states, w[4 * (N + 1) : 4 * (N + 1) + N], w[-3:]


def closed_loop(with_path, keep=()):
    phi = rk4(dynamics(PARAMS), SUBSTEPS, TS)
    plant = rk4(dynamics(PARAMS), PLANT_SUBSTEPS, TS)
    solver, (lbw, ubw, lbg, ubg) = nlp(phi, with_path)
    s = np.array(S0)
    guess = np.concatenate([np.tile(s, N + 1), np.zeros(N), np.zeros(3)])
    checks, tip, power = [], [], []
    for k in range(SAMPLES):
        solution = solver(x0=guess, p=s, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
        status = solver.stats()["return_status"]
        if status != "Solve_Succeeded":
            sys.exit(f"IPOPT at sample {k}: {status}")
        states, forces, eps = unpack(solution["x"])
        if k in keep:
            guess_states, guess_forces, _ = unpack(guess)
            checks.append(
                {
                    "sample": k,
                    "state": s.tolist(),
                    "guess_states": guess_states.tolist(),
                    "guess_forces": guess_forces.tolist(),
                    "force": float(forces[0]),
                    "cost": float(solution["f"]),
                    "slacks": [float(e) for e in eps],
                }
            )
        tip.append(abs(s[0] + PARAMS["l"] * np.sin(s[2])))
        power.append(forces[0] * s[1])
        s = np.array(plant(s, forces[0])).ravel()
        shifted = np.vstack([states[1:], np.array(phi(states[-1], forces[-1])).ravel()])
        guess = np.concatenate([shifted.ravel(), np.append(forces[1:], forces[-1]), eps])
    return checks, {"max_abs_tip": max(tip), "max_power": max(power), "final_state": s.tolist()}


def derive():
    checks, constrained = closed_loop(True, keep=CHECKS)
    _, free = closed_loop(False)
    return {
        "problem": {"horizon": N, "tip": TIP, "power": POWER, "power_floor": POWER_FLOOR},
        "checks": checks,
        "closed_loop": {"with_path": constrained, "without_path": free},
    }


# IPOPT's iterates on another CPU differ by the rounding of its linear solves
# (derive_nonlinear.py's classes); the guesses carry them forward.
TOLERANCES = [("checks/guess_*", 1e-6), ("*", 1e-7)]


if __name__ == "__main__":
    write_or_check(OUT, derive(), TOLERANCES)
