#!/usr/bin/env python3
"""Independent derivation of nonlinear MPC on the double inverted pendulum near its
upright: the NLP solved by IPOPT in its own closed loop.

Run:  python tests/reference/derive_double_pendulum.py            (rewrites double_pendulum_reference.json)
      python tests/reference/derive_double_pendulum.py --check    (fails if the file is stale)

The plant is do-mpc's double inverted pendulum on a cart (examples/DIP), written again
here from its Euler-Lagrange equations (derive_models.py's `double_pendulum`, solved for
the accelerations by CasADi). The problem: RK4 with 4 substeps per sample of
Ts = 0.04 s, a multiple-shooting NLP over N = 20 samples (0.8 s: a horizon the condensed
QP still conditions well, docs/control.md), |F| <= 4 N, the track |x| <= 1.5 m softened by
one slack priced 1000 eps + 1000 eps^2, and the cost
  J = Ts sum_{k<N} [s_k' Q s_k + R F_k^2] + s_N' Q_N s_N,
Q = diag(10, 10, 10, 0.1, 0.1, 0.1), R = 0.01, Q_N = 10 Q, towards the upright at rest.
IPOPT (exact Hessian, tol 1e-12) solves it at every sample of a closed loop on the
nonlinear plant (RK4, 10 substeps), warm-started from its previous solution shifted by
one sample, from both links tilted (theta1 = 0.05, theta2 = -0.03 rad; from 0.15 and
-0.1 rad, |F| <= 4 N cannot catch them within this horizon and IPOPT's loop falls). The file holds,
at 10 samples, the state, IPOPT's guess, its first force and cost, and the loop's final
state.
"""
import pathlib
import sys

import casadi as ca
import numpy as np

from derive_models import double_pendulum
from derive_nonlinear import rk4
from reproducibility import write_or_check

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE / "double_pendulum_reference.json"

TS, N, SUBSTEPS, PLANT_SUBSTEPS = 0.04, 20, 4, 10
Q = [10.0, 10.0, 10.0, 0.1, 0.1, 0.1]
R = 0.01
QN = [10 * q for q in Q]
U_MAX, X_MAX = 4.0, 1.5
RHO_LINEAR, RHO_QUADRATIC = 1000.0, 1000.0
S0 = [0.0, 0.05, -0.03, 0.0, 0.0, 0.0]
SAMPLES = 40
CHECKS = list(range(0, 40, 4))


def model():
    s, u, rhs, _ = double_pendulum()
    return ca.Function("f", [s, u], [rhs])


def nlp(phi):
    S, U, eps, s0 = ca.SX.sym("S", 6, N + 1), ca.SX.sym("U", N), ca.SX.sym("eps"), ca.SX.sym("s0", 6)
    cost, constraints = 0, [S[:, 0] - s0]
    for k in range(N):
        cost += TS * (sum(Q[i] * S[i, k] ** 2 for i in range(6)) + R * U[k] ** 2)
        constraints.append(phi(S[:, k], U[k]) - S[:, k + 1])
    cost += sum(QN[i] * S[i, N] ** 2 for i in range(6)) + RHO_LINEAR * eps + RHO_QUADRATIC * eps**2
    track = [S[0, k] - eps for k in range(1, N + 1)] + [-S[0, k] - eps for k in range(1, N + 1)]
    w = ca.vertcat(ca.reshape(S, -1, 1), U, eps)
    solver = ca.nlpsol(
        "double_pendulum",
        "ipopt",
        {"x": w, "p": s0, "f": cost, "g": ca.vertcat(*constraints, *track)},
        {"ipopt": {"tol": 1e-12, "bound_relax_factor": 0.0, "print_level": 0, "max_iter": 3000, "sb": "yes"}, "print_time": False},
    )
    lbw = [-ca.inf] * (6 * (N + 1)) + [-U_MAX] * N + [0.0]
    ubw = [ca.inf] * (6 * (N + 1)) + [U_MAX] * N + [ca.inf]
    lbg = [0.0] * (6 * (N + 1)) + [-ca.inf] * (2 * N)
    ubg = [0.0] * (6 * (N + 1)) + [X_MAX] * (2 * N)
    return solver, (lbw, ubw, lbg, ubg)


def unpack(w):
    w = np.asarray(w).ravel()
    return w[: 6 * (N + 1)].reshape(N + 1, 6), w[6 * (N + 1) : 6 * (N + 1) + N], float(w[-1])


def derive():
    f = model()
    phi, plant = rk4(f, SUBSTEPS, TS), rk4(f, PLANT_SUBSTEPS, TS)
    solver, (lbw, ubw, lbg, ubg) = nlp(phi)
    s = np.array(S0)
    guess = np.concatenate([np.tile(s, N + 1), np.zeros(N), [0.0]])
    checks = []
    for k in range(SAMPLES):
        solution = solver(x0=guess, p=s, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
        status = solver.stats()["return_status"]
        if status != "Solve_Succeeded":
            sys.exit(f"IPOPT at sample {k}: {status}")
        states, forces, eps = unpack(solution["x"])
        if k in CHECKS:
            guess_states, guess_forces, _ = unpack(guess)
            checks.append(
                {
                    "sample": k,
                    "state": s.tolist(),
                    "guess_states": guess_states.tolist(),
                    "guess_forces": guess_forces.tolist(),
                    "force": float(forces[0]),
                    "cost": float(solution["f"]),
                }
            )
        s = np.array(plant(s, forces[0])).ravel()
        shifted = np.vstack([states[1:], np.array(phi(states[-1], forces[-1])).ravel()])
        guess = np.concatenate([shifted.ravel(), np.append(forces[1:], forces[-1]), [eps]])
    return {
        "problem": {"ts": TS, "horizon": N, "substeps": SUBSTEPS, "states_weights": Q, "input_weight": R,
                    "terminal_weights": QN, "u_max": U_MAX, "x_max": X_MAX, "initial_state": S0},
        "checks": checks,
        "final_state": s.tolist(),
    }


# IPOPT's iterates on another CPU differ by the rounding of its linear solves
# (derive_nonlinear.py's classes); the guesses carry them forward.
TOLERANCES = [("checks/guess_*", 1e-6), ("*", 1e-7)]


if __name__ == "__main__":
    write_or_check(OUT, derive(), TOLERANCES)
