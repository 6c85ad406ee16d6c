#!/usr/bin/env python3
"""Independent derivation of the nonlinear MPC's numbers: the swing-up NLP solved by IPOPT.

Run:  python tests/reference/derive_nonlinear.py            (rewrites nonlinear_reference.json)
      python tests/reference/derive_nonlinear.py --check    (fails if the file is stale)
      python tests/reference/derive_nonlinear.py --timing   (IPOPT's time per sample only)

Nothing here is shared with the Rust code. The problem is written from its statement
(docs/control.md, "Nonlinear MPC"): equations (5)-(6) of the paper solved for the
accelerations by CasADi's symbolic algebra, RK4 with 4 substeps per sample, a
multiple-shooting NLP over N = 60 samples of 0.05 s with the nodes and forces as
unknowns, |F| <= 40 N, the track bound |x| <= 0.8 m softened by one slack eps >= 0
priced 1000 eps + 1000 eps^2, and the cost
  J = Ts sum_{k<N} [(s_k - s_ref)' Q (s_k - s_ref) + R F_k^2] + (s_N - s_ref)' Q_N (s_N - s_ref).
IPOPT (exact Hessian, tol 1e-12) solves it to convergence at every sample of a closed
loop on the nonlinear plant (RK4, 10 substeps per sample), warm-started from the
previous solution shifted by one sample, from s0 = [0, 0, pi, 0].

The file holds, at 20 samples along the swing-up, the measured state, the initial guess
IPOPT started from, its optimal first force and cost; and the closed loops' figures
(when the pendulum is up, when it has settled, the largest |x|) for the nominal plant
and for the pendulum 20 % heavier than the model.
"""
import json
import math
import pathlib
import sys
import time

import casadi as ca
import numpy as np

from reproducibility import write_or_check

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE / "nonlinear_reference.json"

# Table I of the paper.
PARAMS = dict(M=4.0, m=0.36, l=0.42, I=0.08433, f=6.5, C=0.00652, g=9.81)
TS, N, SUBSTEPS, PLANT_SUBSTEPS = 0.05, 60, 4, 10
Q = [10.0, 1.0, 10.0, 0.1]
R = 0.001
QN = [100.0, 10.0, 100.0, 10.0]
U_MAX, X_MAX = 40.0, 0.8
RHO_LINEAR, RHO_QUADRATIC = 1000.0, 1000.0
S0 = [0.0, 0.0, math.pi, 0.0]
SAMPLES = 80
CHECKS = list(range(0, 60, 3))


def dynamics(params):
    """d/dt s for the force F: (5)-(6) solved for x'' and theta'' symbolically."""
    s, F = ca.SX.sym("s", 4), ca.SX.sym("F")
    M, m, l, I, f, C, g = (params[k] for k in ("M", "m", "l", "I", "f", "C", "g"))
    xd, th, thd = s[1], s[2], s[3]
    xdd, thdd = ca.SX.sym("xdd"), ca.SX.sym("thdd")
    # (5): (M + m) x'' + f x' + m l (theta'' cos theta - theta'^2 sin theta) = F
    # (6): I theta'' + C theta' - m l g sin theta + m l x'' cos theta = 0
    eq5 = (M + m) * xdd + f * xd + m * l * (thdd * ca.cos(th) - thd**2 * ca.sin(th)) - F
    eq6 = I * thdd + C * thd - m * l * g * ca.sin(th) + m * l * xdd * ca.cos(th)
    unknowns = ca.vertcat(xdd, thdd)
    residual = ca.vertcat(eq5, eq6)
    jacobian = ca.jacobian(residual, unknowns)
    accelerations = -ca.solve(jacobian, ca.substitute(residual, unknowns, ca.DM.zeros(2)))
    return ca.Function("f", [s, F], [ca.vertcat(xd, accelerations[0], thd, accelerations[1])])


def rk4(f, substeps, ts):
    """The RK4 map of f(s, F) over ts in `substeps` steps, F held."""
    s, F = ca.SX.sym("s", f.size1_in(0)), ca.SX.sym("F", f.size1_in(1))
    h, x = ts / substeps, s
    for _ in range(substeps):
        k1 = f(x, F)
        k2 = f(x + h / 2 * k1, F)
        k3 = f(x + h / 2 * k2, F)
        k4 = f(x + h * k3, F)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("phi", [s, F], [x])


def nlp(phi):
    """The multiple-shooting NLP with the measured state as parameter."""
    S, U, eps, s0 = ca.SX.sym("S", 4, N + 1), ca.SX.sym("U", N), ca.SX.sym("eps"), ca.SX.sym("s0", 4)
    cost, constraints = 0, [S[:, 0] - s0]
    for k in range(N):
        cost += TS * (sum(Q[i] * S[i, k] ** 2 for i in range(4)) + R * U[k] ** 2)
        constraints.append(phi(S[:, k], U[k]) - S[:, k + 1])
    cost += sum(QN[i] * S[i, N] ** 2 for i in range(4)) + RHO_LINEAR * eps + RHO_QUADRATIC * eps**2
    # The soft track bound at the nodes 1..N: -0.8 - eps <= x_k <= 0.8 + eps.
    track = [S[0, k] - eps for k in range(1, N + 1)] + [-S[0, k] - eps for k in range(1, N + 1)]
    w = ca.vertcat(ca.reshape(S, -1, 1), U, eps)
    g = ca.vertcat(*constraints, *track)
    solver = ca.nlpsol(
        "swing_up",
        "ipopt",
        {"x": w, "p": s0, "f": cost, "g": g},
        {"ipopt": {"tol": 1e-12, "bound_relax_factor": 0.0, "print_level": 0, "max_iter": 3000, "sb": "yes"}, "print_time": False},
    )
    lbw = [-ca.inf] * (4 * (N + 1)) + [-U_MAX] * N + [0.0]
    ubw = [ca.inf] * (4 * (N + 1)) + [U_MAX] * N + [ca.inf]
    lbg = [0.0] * (4 * (N + 1)) + [-ca.inf] * (2 * N)
    ubg = [0.0] * (4 * (N + 1)) + [X_MAX] * (2 * N)
    return solver, (lbw, ubw, lbg, ubg)


def unpack(w):
    w = np.asarray(w).ravel()
    states = w[: 4 * (N + 1)].reshape(N + 1, 4)  # column-major reshape of S: node by node
    return states, w[4 * (N + 1) : 4 * (N + 1) + N], float(w[-1])


def pack(states, forces, eps):
    return np.concatenate([np.asarray(states).ravel(), forces, [eps]])


def closed_loop(plant_params, samples=SAMPLES, keep=()):
    f_model = dynamics(PARAMS)
    phi = rk4(f_model, SUBSTEPS, TS)
    plant = rk4(dynamics(plant_params), PLANT_SUBSTEPS, TS)
    solver, (lbw, ubw, lbg, ubg) = nlp(phi)
    s = np.array(S0)
    guess = pack(np.tile(s, (N + 1, 1)), np.zeros(N), 0.0)
    trajectory, checks, times = [], [], []
    for k in range(samples):
        started = time.perf_counter()
        solution = solver(x0=guess, p=s, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
        times.append(time.perf_counter() - started)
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
                    "slack": eps,
                }
            )
        trajectory.append((s.copy(), float(forces[0])))
        s = np.array(plant(s, forces[0])).ravel()
        shifted_states = np.vstack([states[1:], np.array(phi(states[-1], forces[-1])).ravel()])
        guess = pack(shifted_states, np.append(forces[1:], forces[-1]), eps)
    return trajectory, checks, times


def figures(trajectory):
    """When |theta| < 0.05 from then on, when |x| < 0.01 too, and the largest |x| and |F|."""
    up = settled = None
    for k in range(len(trajectory)):
        rest = trajectory[k:]
        if up is None and all(abs(s[2]) < 0.05 for s, _ in rest):
            up = k * TS
        if settled is None and all(abs(s[2]) < 0.05 and abs(s[0]) < 0.01 for s, _ in rest):
            settled = k * TS
    return {
        "up_s": up,
        "settled_s": settled,
        "max_abs_x": max(abs(s[0]) for s, _ in trajectory),
        "max_abs_force": max(abs(u) for _, u in trajectory),
    }


def derive():
    nominal, checks, _ = closed_loop(PARAMS, keep=CHECKS)
    heavy_mass = 1.2 * PARAMS["m"]
    heavy = dict(PARAMS, m=heavy_mass, I=PARAMS["I"] * 1.2)
    heavy_run, _, _ = closed_loop(heavy)
    return {
        "problem": {
            "ts": TS,
            "horizon": N,
            "substeps": SUBSTEPS,
            "plant_substeps": PLANT_SUBSTEPS,
            "states_weights": Q,
            "input_weight": R,
            "terminal_weights": QN,
            "u_max": U_MAX,
            "x_max": X_MAX,
            "soft": [RHO_LINEAR, RHO_QUADRATIC],
        },
        "checks": checks,
        "closed_loop": {"nominal": figures(nominal), "pendulum_20_percent_heavier": figures(heavy_run)},
    }


def timing():
    """IPOPT's time per sample over the nominal swing-up: median and p99 in microseconds."""
    _, _, times = closed_loop(PARAMS, samples=SAMPLES)
    micros = np.array(times) * 1e6
    print(json.dumps({"samples": len(times), "p50_us": float(np.median(micros)), "p99_us": float(np.percentile(micros, 99))}))


def main():
    if "--timing" in sys.argv:
        timing()
        return
    # IPOPT stops at tol 1e-12 on the scaled KKT error; its iterates differ across
    # machines by the rounding of its linear solves, about 1e-9 in the first force.
    write_or_check(OUT, derive(), [("checks/guess_*", 1e-6), ("*", 1e-7)])


if __name__ == "__main__":
    main()
