#!/usr/bin/env python3
"""Independent derivation of the zmpc control core's numbers with numpy and scipy.

Run:  python tests/reference/derive_reference.py            (rewrites paper_reference.json)
      python tests/reference/derive_reference.py --check    (fails if the file is stale)
      python tests/reference/derive_reference.py --check --perturb 1e-15   (README.md: the tolerances)

Nothing here is shared with the Rust code. Each quantity is derived a different way:
- A, B of eq. (7) by solving the linearised mass-matrix equations (5)-(6) numerically,
  not from the closed-form entries a22..b4;
- Am, Bm by scipy's zero-order-hold discretisation;
- F and Phi (eq. 15) by explicit matrix powers, not by recursion;
- gains and the spectral radius with numpy's solve and eigvals;
- Hildreth's QP as a literal transcription of Wang's QPhild.m (2009, p. 62), its plan
  then projected onto the hard input bounds as docs/control.md states;
- the closed loop with its own RK4 of the nonlinear model (5)-(6).
The Rust tests read paper_reference.json and compare within stated tolerances.
"""
import pathlib

import numpy as np
from scipy.signal import cont2discrete

from reproducibility import MODEL, perturbed, through, write_or_check

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE / "paper_reference.json"

# Table I.
M, m, l, I, f, C, g = perturbed([4.0, 0.36, 0.42, 0.08433, 6.5, 0.00652, 9.81])
TS, NP, NC, RW = 0.1, 20, 3, 0.001


def mass_matrix(theta):
    return np.array([[M + m, m * l * np.cos(theta)], [m * l * np.cos(theta), I]])


def linearised():
    """x'' and theta'' from [[M0, ml], [ml, I]] [x''; theta''] = [F - f x'; m l g theta - C theta']."""
    inverse = np.linalg.inv(mass_matrix(0.0))
    # Right-hand side as a linear map of [x, x', theta, theta', F].
    rhs = np.array([[0, -f, 0, 0, 1], [0, 0, m * l * g, -C, 0]], dtype=float)
    accelerations = inverse @ rhs
    A = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[2, 3] = 1.0
    A[1, :] = accelerations[0, :4]
    A[3, :] = accelerations[1, :4]
    B = np.array([0.0, accelerations[0, 4], 0.0, accelerations[1, 4]])
    return A, B


def nonlinear_derivative(state, force):
    _, x_dot, theta, theta_dot = state
    rhs = np.array(
        [force - f * x_dot + m * l * theta_dot**2 * np.sin(theta), m * l * g * np.sin(theta) - C * theta_dot]
    )
    x_ddot, theta_ddot = np.linalg.solve(mass_matrix(theta), rhs)
    return np.array([x_dot, x_ddot, theta_dot, theta_ddot])


def rk4(state, force, ts, substeps):
    dt = ts / substeps
    for _ in range(substeps):
        k1 = nonlinear_derivative(state, force)
        k2 = nonlinear_derivative(state + dt / 2 * k1, force)
        k3 = nonlinear_derivative(state + dt / 2 * k2, force)
        k4 = nonlinear_derivative(state + dt * k3, force)
        state = state + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return state


def augmented(Am, Bm, c):
    n = Am.shape[0]
    A = np.eye(n + 1)
    A[:n, :n] = Am
    A[n, :n] = c @ Am
    B = np.concatenate([Bm, [c @ Bm]])
    Cout = np.zeros(n + 1)
    Cout[n] = 1.0
    return A, B, Cout


def prediction(A, B, Cout, np_, nc):
    F = np.array([Cout @ np.linalg.matrix_power(A, i) for i in range(1, np_ + 1)])
    Phi = np.zeros((np_, nc))
    for i in range(np_):
        for j in range(min(i + 1, nc)):
            Phi[i, j] = Cout @ np.linalg.matrix_power(A, i - j) @ B
    return F, Phi


def qphild(H, fvec, A_cons, b, max_iterations=38, tolerance=1e-7):
    """Wang's QPhild.m, transcribed; returns (eta, status, sweeps, lambda)."""
    eta = -np.linalg.solve(H, fvec)
    if np.all(A_cons @ eta <= b):
        return eta, "unconstrained", 0, np.zeros(len(b))
    P = A_cons @ np.linalg.solve(H, A_cons.T)
    d = A_cons @ np.linalg.solve(H, fvec) + b
    lam = np.zeros(len(b))
    status, sweeps = "iteration_limit", max_iterations
    for km in range(1, max_iterations + 1):
        lam_p = lam.copy()
        for i in range(len(b)):
            w = P[i, :] @ lam - P[i, i] * lam[i] + d[i]
            lam[i] = max(0.0, -w / P[i, i])
        al = (lam - lam_p) @ (lam - lam_p)
        if al < tolerance:
            status, sweeps = "optimal", km
            break
    eta = -np.linalg.solve(H, fvec) - np.linalg.solve(H, A_cons.T @ lam)
    return eta, status, sweeps, lam


class Mpc:
    """Wang's MPC for the paper's cart, with optional du, u and state bounds."""

    def __init__(self, du=None, u=None, states=(), rw=RW):
        A, B = linearised()
        Am, Bm, *_ = cont2discrete((A, B.reshape(4, 1), np.eye(4), np.zeros((4, 1))), TS, method="zoh")
        self.Am, self.Bm = Am, Bm[:, 0]
        self.c = np.array([1.0, 0, 0, 0])
        self.A, self.B, self.Cout = augmented(self.Am, self.Bm, self.c)
        self.F, self.Phi = prediction(self.A, self.B, self.Cout, NP, NC)
        self.rw = rw
        self.E = 2 * (self.Phi.T @ self.Phi + rw * np.eye(NC))
        self.du, self.u, self.states = du, u, list(states)
        self.state_predictions = []
        for index, lo, hi in self.states:
            e = np.zeros(4)
            e[index] = 1.0
            As, Bs, Cs = augmented(self.Am, self.Bm, e)
            self.state_predictions.append((index, lo, hi) + prediction(As, Bs, Cs, NP, NC))
        self.x_prev, self.u_prev = None, 0.0

    def qp(self, state, r):
        dx = np.zeros(4) if self.x_prev is None else state - self.x_prev
        x_aug = np.concatenate([dx, [self.c @ state]])
        Rs = np.full(NP, r)
        g = -2 * self.Phi.T @ (Rs - self.F @ x_aug)
        rows, rhs = [], []
        if self.u is not None:
            C2 = np.tril(np.ones((NC, NC)))
            rows += [-C2, C2]
            rhs += [np.full(NC, -self.u[0] + self.u_prev), np.full(NC, self.u[1] - self.u_prev)]
        if self.du is not None:
            rows += [-np.eye(NC), np.eye(NC)]
            rhs += [np.full(NC, -self.du[0]), np.full(NC, self.du[1])]
        for index, lo, hi, Fs, Phis in self.state_predictions:
            free = Fs @ np.concatenate([dx, [state[index]]])
            rows += [-Phis, Phis]
            rhs += [-lo + free, hi - free]
        A_cons = np.vstack(rows) if rows else np.zeros((0, NC))
        b = np.concatenate(rhs) if rhs else np.zeros(0)
        return x_aug, Rs, g, A_cons, b

    def project(self, dU):
        """The plan projected onto the hard input bounds, sample by sample: du clipped,
        then u = u_prev + du clipped (docs/control.md); returns the applied moves."""
        moves, before = [], self.u_prev
        for move in dU:
            if self.du is not None:
                move = min(max(move, self.du[0]), self.du[1])
            u = before + move
            if self.u is not None:
                u = min(max(u, self.u[0]), self.u[1])
            moves.append(u - before)
            before = u
        return np.array(moves)

    def step(self, state, r):
        x_aug, Rs, g, A_cons, b = self.qp(state, r)
        dU, status, sweeps, _ = qphild(self.E, g, A_cons, b)
        residual = Rs - self.F @ x_aug - self.Phi @ dU
        cost = residual @ residual + self.rw * dU @ dU
        dU = self.project(dU)
        u = self.u_prev + dU[0]
        self.x_prev, self.u_prev = state.copy(), u
        return u, dU, cost, status, sweeps


def closed_loop(controller, steps=150, substeps=10):
    state = np.zeros(4)
    rows = []
    for k in range(steps):
        t = k * TS
        r = 1.0 if t >= 1.0 - 1e-9 * TS else 0.0
        u, dU, cost, status, sweeps = controller.step(state, r)
        rows.append({"state": state.tolist(), "u": u, "du": dU[0], "cost": cost, "status": status, "iterations": sweeps})
        state = rk4(state, u, TS, substeps)
    return rows


def spectral_radius(rw):
    c = Mpc(rw=rw)
    H = c.Phi.T @ c.Phi + rw * np.eye(NC)
    gain = np.linalg.solve(H, c.Phi.T)[0]
    kmpc = gain @ c.F
    return float(max(abs(np.linalg.eigvals(c.A - np.outer(c.B, kmpc)))))


def derive():
    A, B = linearised()
    c = Mpc()
    H = c.Phi.T @ c.Phi + RW * np.eye(NC)
    first_row = np.linalg.solve(H, c.Phi.T)[0]
    ky = float(first_row @ np.ones(NP))
    kmpc = first_row @ c.F

    # One step of an unconstrained controller from a non-trivial state.
    unconstrained = Mpc(du=None)
    previous = np.array([0.1, -0.2, 0.03, 0.1])
    state = np.array([0.12, -0.15, 0.02, 0.05])
    unconstrained.x_prev, unconstrained.u_prev = previous, 1.5
    x_aug, Rs, g, _, _ = unconstrained.qp(state, 1.0)
    dU = np.linalg.solve(H, c.Phi.T @ (Rs - c.F @ x_aug))
    residual = Rs - c.F @ x_aug - c.Phi @ dU
    cost = residual @ residual + RW * dU @ dU

    # One step of a controller with every kind of bound, from a state that activates them.
    bounded = Mpc(du=(-10.0, 10.0), u=(-20.0, 20.0), states=[(0, -0.5, 1.1), (2, -0.05, 0.05)])
    bounded.x_prev, bounded.u_prev = previous, 15.0
    _, _, g_b, A_b, b_b = bounded.qp(state, 1.0)
    dU_b, status_b, sweeps_b, _ = qphild(bounded.E, g_b, A_b, b_b)

    return {
        "generated_by": "tests/reference/derive_reference.py",
        "ts": TS, "np": NP, "nc": NC, "rw": RW,
        "a_continuous": A.tolist(), "b_continuous": B.tolist(),
        "am": c.Am.tolist(), "bm": c.Bm.tolist(),
        "f": c.F.tolist(), "phi": c.Phi.tolist(),
        "ky": ky, "kmpc": kmpc.tolist(),
        "spectral_radius": {"0.001": spectral_radius(0.001), "0.1": spectral_radius(0.1)},
        "one_step": {
            "previous_state": previous.tolist(), "state": state.tolist(), "previous_u": 1.5, "reference": 1.0,
            "delta_u": dU.tolist(), "cost": float(cost),
        },
        "bounded_step": {
            "config": {"constraints": {"du": [-10, 10], "u": [-20, 20],
                                       "states": [{"index": 0, "min": -0.5, "max": 1.1},
                                                  {"index": 2, "min": -0.05, "max": 0.05}]}},
            "previous_state": previous.tolist(), "state": state.tolist(), "previous_u": 15.0, "reference": 1.0,
            "m": A_b.tolist(), "b": b_b.tolist(), "g": g_b.tolist(),
            "delta_u": dU_b.tolist(), "status": status_b, "iterations": sweeps_b,
        },
        "trajectories": {
            "paper-unconstrained": closed_loop(Mpc(du=None)),
            "paper-constrained": closed_loop(Mpc(du=(-10.0, 10.0))),
        },
    }


def tolerances():
    """--check's tolerances (reproducibility.py): the gains, the spectral radii, both
    steps and the closed loops come through solves with E = 2 (Phi^T Phi + rw I), the
    models are MODEL, the rest is DIRECT."""
    solved = through(Mpc().E)
    return [(key, MODEL) for key in ("a_continuous", "b_continuous", "am", "bm")] + [
        (pattern, solved)
        for pattern in ("ky", "kmpc", "spectral_radius/*", "one_step/*", "bounded_step/delta_u", "trajectories/*")
    ]


def main():
    write_or_check(OUT, derive(), tolerances())


if __name__ == "__main__":
    main()
