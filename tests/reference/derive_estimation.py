#!/usr/bin/env python3
"""Independent derivation of the estimator's and the soft bounds' numbers.

Run:  python tests/reference/derive_estimation.py            (rewrites estimation_reference.json)
      python tests/reference/derive_estimation.py --check    (fails if the file is stale)
      python tests/reference/derive_estimation.py --check --perturb 1e-15   (README.md: the tolerances)

Nothing here is shared with the Rust code. Each quantity is derived a different way:
- the Kalman gain from scipy's solve_discrete_are on the filter's dual (A_e^T, C_e^T),
  where the Rust core runs a doubling algorithm;
- a closed loop of the linearised cart, discretised by scipy, with a 1 N force on it
  from k = 30 that the controller does not know, measured in x and theta only: the
  filter's equations of docs/control.md, and each step's QP (-10 <= du <= 10) solved by
  quadprog (Goldfarb-Idnani) from matrices built here;
- soft QPs with an explicit slack variable solved by quadprog, and the hard QPs beside
  them (infeasible ones reported as such), with the hard multipliers.
"""
import math
import pathlib

import numpy as np
import quadprog
from scipy.linalg import solve_discrete_are
from scipy.signal import cont2discrete

import derive_reference as paper
from derive_mimo import augmented, prediction
from reproducibility import through, write_or_check

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE / "estimation_reference.json"

TS, NP, NC, RW = 0.1, 20, 3, 0.003
MEASURED = [0, 2]
# The estimator's defaults (docs/control.md, "Estimation").
PROCESS = [1e-8, 1e-6, 1e-8, 1e-4]
DISTURBANCE = [0.01]
DEFAULT_MEASUREMENT = [(2e-5) ** 2 / 12, (2 * math.pi / 4096) ** 2 / 12]
# A sensor's variance q^2/12 + sigma^2, as zmpc-agent derives it from a scenario.
NOISY_MEASUREMENT = [(2e-5) ** 2 / 12 + 1e-8, 0.0015 ** 2 / 12 + 1e-6]


def discrete_cart():
    A, B = paper.linearised()
    Am, Bm, *_ = cont2discrete((A, B.reshape(4, 1), np.eye(4), np.zeros((4, 1))), TS, method="zoh")
    return Am, Bm


def kalman(Am, Bm, measurement):
    n, m = Bm.shape
    Ae = np.block([[Am, Bm], [np.zeros((m, n)), np.eye(m)]])
    Ce = np.zeros((len(MEASURED), n + m))
    for row, index in enumerate(MEASURED):
        Ce[row, index] = 1.0
    Q = np.diag(PROCESS + DISTURBANCE)
    R = np.diag(measurement)
    P = solve_discrete_are(Ae.T, Ce.T, Q, R)
    L = P @ Ce.T @ np.linalg.inv(Ce @ P @ Ce.T + R)
    radius = float(max(abs(np.linalg.eigvals((np.eye(n + m) - L @ Ce) @ Ae))))
    return Ae, Ce, P, L, radius


def solve(E, g, M, b):
    """min 1/2 x'Ex + g'x s.t. Mx <= b by quadprog: (x, multipliers), or None if infeasible."""
    try:
        x, _, _, _, multipliers, _ = quadprog.solve_qp(E, -g, -M.T, -b, 0)
    except ValueError:
        return None
    return x, multipliers


class Mpc:
    """Wang's MPC of the cart position with -10 <= du <= 10, one QP per step."""

    def __init__(self, Am, Bm):
        Cy = np.array([[1.0, 0, 0, 0]])
        self.A, self.B, self.C = augmented(Am, Bm, Cy)
        self.F, self.Phi = prediction(self.A, self.B, self.C, NP, NC)
        self.E = 2 * (self.Phi.T @ self.Phi + RW * np.eye(NC))
        self.M = np.vstack([-np.eye(NC), np.eye(NC)])
        self.b = np.full(2 * NC, 10.0)
        self.x_prev, self.u_prev = None, 0.0

    def step(self, x, r):
        dx = np.zeros(4) if self.x_prev is None else x - self.x_prev
        x_aug = np.concatenate([dx, [x[0]]])
        g = -2 * self.Phi.T @ (np.full(NP, r) - self.F @ x_aug)
        dU, _ = solve(self.E, g, self.M, self.b)
        u = self.u_prev + dU[0]
        self.x_prev, self.u_prev = x.copy(), u
        return u


def closed_loop(Am, Bm, L):
    """The session's rules with an estimator: the first measurement initialises x-hat
    (unmeasured states and d-hat 0), then each sample predicts with the last command
    and corrects with z."""
    mpc = Mpc(Am, Bm)
    x = np.zeros(4)
    xi = None
    rows = []
    u = 0.0
    for k in range(80):
        z = x[MEASURED]
        if xi is None:
            xi = np.zeros(5)
            xi[MEASURED] = z
        else:
            prior = np.concatenate([Am @ xi[:4] + Bm[:, 0] * (u + xi[4]), [xi[4]]])
            xi = prior + L @ (z - prior[MEASURED])
        r = 1.0 if k >= 10 else 0.0
        u = mpc.step(xi[:4].copy(), r)
        rows.append({"x": x.tolist(), "xhat": xi[:4].tolist(), "dhat": float(xi[4]), "u": float(u)})
        force = u + (1.0 if k >= 30 else 0.0)
        x = Am @ x + Bm[:, 0] * force
    return rows


def soft_qps(Am, Bm):
    """The step of x(k) after a sample at rest, under |u| <= 40, |du| <= 10 and
    |theta| <= 0.05 (soft, at the default price: linear 1000, quadratic 1000), r = 0."""
    Cy = np.array([[1.0, 0, 0, 0]])
    A, B, C = augmented(Am, Bm, Cy)
    F, Phi = prediction(A, B, C, NP, NC)
    At, Bt, Ct = augmented(Am, Bm, np.array([[0, 0, 1.0, 0]]))
    Ft, Phit = prediction(At, Bt, Ct, NP, NC)
    H = Phi.T @ Phi + RW * np.eye(NC)
    L = np.tril(np.ones((NC, NC)))
    linear, quadratic = 1000.0, 1000.0
    cases = []
    for name, x in [("feasible", [0.0, 0.0, 0.03, 0.0]), ("tilted", [0.0, 0.0, 0.08, 0.0]),
                    ("push", [0.0, 0.0, 0.03, 0.6])]:
        x = np.array(x)
        x_aug = np.concatenate([x, [x[0]]])  # after a sample at rest: dx = x
        theta_aug = np.concatenate([x, [x[2]]])
        e = np.zeros(NP) - F @ x_aug
        g = -2 * Phi.T @ e
        free = Ft @ theta_aug
        M_hard = np.vstack([-L, L, -np.eye(NC), np.eye(NC), -Phit, Phit])
        b_hard = np.concatenate([np.full(NC, 40.0), np.full(NC, 40.0), np.full(2 * NC, 10.0),
                                 0.05 + free, 0.05 - free])
        hard = solve(2 * H, g, M_hard, b_hard)
        # The soft QP: unknowns [dU; eps], the angle rows minus eps, and -eps <= 0.
        E = np.zeros((NC + 1, NC + 1))
        E[:NC, :NC] = 2 * H
        E[NC, NC] = 2 * quadratic
        slack_column = np.zeros((M_hard.shape[0], 1))
        slack_column[4 * NC:] = -1.0
        M_soft = np.vstack([np.hstack([M_hard, slack_column]), np.concatenate([np.zeros(NC), [-1.0]])])
        b_soft = np.concatenate([b_hard, [0.0]])
        soft, _ = solve(E, np.concatenate([g, [linear]]), M_soft, b_soft)
        dU, eps = soft[:NC], soft[NC]
        cost = float(e @ e + dU @ H @ dU + g @ dU + linear * eps + quadratic * eps * eps)
        case = {"name": name, "state": x.tolist(), "du": dU.tolist(), "slack": float(eps), "cost": cost,
                "hard_feasible": hard is not None}
        if hard is not None:
            case["hard_du"] = hard[0].tolist()
            case["hard_angle_multiplier_sum"] = float(hard[1][4 * NC:].sum())
        cases.append(case)
    return cases


def derive():
    Am, Bm = discrete_cart()
    estimators = {}
    for name, measurement in [("defaults", DEFAULT_MEASUREMENT), ("noisy_sensor", NOISY_MEASUREMENT)]:
        _, _, P, L, radius = kalman(Am, Bm, measurement)
        estimators[name] = {"measurement_noise": measurement, "covariance": P.tolist(), "gain": L.tolist(),
                            "error_radius": radius}
    L = np.array(estimators["defaults"]["gain"])
    return {
        "generated_by": "tests/reference/derive_estimation.py",
        "measured": MEASURED, "process_noise": PROCESS, "disturbance_noise": DISTURBANCE,
        "estimators": estimators,
        "closed_loop": {"rw": RW, "disturbance_from": 30, "rows": closed_loop(Am, Bm, L)},
        "soft": {"rw": RW, "cases": soft_qps(Am, Bm)},
    }


def tolerances():
    """--check's tolerances (reproducibility.py): each filter's covariance P, its gain
    L = P C^T S^-1 and its error radius come through the Riccati equation, whose
    solution's entries span 1e-11 to 1e-2 (P's condition number stands for the
    equation's); the closed loop is driven by the default filter's gain and by QPs with
    E; the soft cases' QPs are solved through E as well (quadprog)."""
    Am, Bm = discrete_cart()
    filters = {name: through(kalman(Am, Bm, measurement)[2])
               for name, measurement in (("defaults", DEFAULT_MEASUREMENT), ("noisy_sensor", NOISY_MEASUREMENT))}
    qp = through(Mpc(Am, Bm).E)
    return [(f"estimators/{name}/{key}", tolerance) for name, tolerance in filters.items()
            for key in ("covariance", "gain", "error_radius")] + [
        ("closed_loop/rows/*", max(filters["defaults"], qp)),
        ("soft/cases/*", qp),
    ]


def main():
    write_or_check(OUT, derive(), tolerances())


if __name__ == "__main__":
    main()
