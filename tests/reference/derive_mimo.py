#!/usr/bin/env python3
"""Independent derivation of the control core's numbers for several inputs and outputs.

Run:  python tests/reference/derive_mimo.py            (rewrites mimo_reference.json)
      python tests/reference/derive_mimo.py --check    (fails if the file is stale)
      python tests/reference/derive_mimo.py --check --perturb 1e-15   (README.md: the tolerances)

Nothing here is shared with the Rust code. Each quantity is derived a different way:
- the augmented model by its block definition (Wang 2009, eq. 1.38) with numpy blocks;
- F and Phi by explicit matrix powers, block by block (outputs inner, inputs inner);
- the weighted Hessian with Kronecker products, Q = I_Np (x) diag(q), R = I_Nc (x) diag(r);
- K_y and K_mpc with numpy's solve, and the spectral radius with eigvals;
- the unconstrained closed loop by solving the normal equations at every step.
Two plants: a 2-input, 2-output discrete plant with a coupled, open-loop unstable mode,
and the paper's cart with outputs [x, theta] (its nonlinear model from
derive_reference.py, integrated by its own RK4).
"""
import pathlib

import numpy as np
from scipy.signal import cont2discrete

import derive_reference as paper
from reproducibility import perturbed, through, write_or_check

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE / "mimo_reference.json"

# The 2x2 plant, discrete with ts = 0.1: an unstable mode (|lambda| = 1.14) coupling
# both inputs and both outputs.
COUPLED_A = perturbed([[1.1, 0.2, 0.0], [0.0, 0.8, 0.1], [0.3, 0.0, 0.7]])
COUPLED_B = perturbed([[0.5, 0.1], [0.0, 0.4], [0.2, 0.6]])
COUPLED_C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
COUPLED = {
    "plant": {"state_space": {"a": COUPLED_A.tolist(), "b": COUPLED_B.tolist(), "c": COUPLED_C.tolist(),
                              "discrete": True}},
    "ts": 0.1, "np": 20, "nc": 3, "weights": {"outputs": [1.0, 2.0], "du": [0.05, 0.1]}, "constraints": {},
}
CART = {
    "plant": {"cart_pendulum": {"outputs": [0, 2]}},
    "ts": 0.1, "np": 20, "nc": 3, "rw": 0.003, "weights": {"outputs": [1.0, 0.5]}, "constraints": {},
}


def augmented(Am, Bm, Cm):
    n, m, p = Am.shape[0], Bm.shape[1], Cm.shape[0]
    A = np.block([[Am, np.zeros((n, p))], [Cm @ Am, np.eye(p)]])
    B = np.vstack([Bm, Cm @ Bm])
    C = np.hstack([np.zeros((p, n)), np.eye(p)])
    return A, B, C


def prediction(A, B, C, np_, nc):
    p, m = C.shape[0], B.shape[1]
    F = np.vstack([C @ np.linalg.matrix_power(A, i) for i in range(1, np_ + 1)])
    Phi = np.zeros((np_ * p, nc * m))
    for i in range(np_):
        for j in range(min(i + 1, nc)):
            Phi[i * p:(i + 1) * p, j * m:(j + 1) * m] = C @ np.linalg.matrix_power(A, i - j) @ B
    return F, Phi


class Unconstrained:
    """Wang's MPC for m inputs and p outputs, unconstrained, solved by the normal equations."""

    def __init__(self, Am, Bm, Cm, np_, nc, q, r):
        self.Am, self.Bm, self.Cm, self.np_, self.nc = Am, Bm, Cm, np_, nc
        self.A, self.B, self.C = augmented(Am, Bm, Cm)
        self.F, self.Phi = prediction(self.A, self.B, self.C, np_, nc)
        self.m, self.p = Bm.shape[1], Cm.shape[0]
        self.Q = np.kron(np.eye(np_), np.diag(q))
        self.R = np.kron(np.eye(nc), np.diag(r))
        self.H = self.Phi.T @ self.Q @ self.Phi + self.R
        K = np.linalg.solve(self.H, self.Phi.T @ self.Q)[: self.m]
        self.ky = K @ np.kron(np.ones((np_, 1)), np.eye(self.p))
        self.kmpc = K @ self.F
        self.x_prev, self.u_prev = None, np.zeros(self.m)

    def spectral_radius(self):
        return float(max(abs(np.linalg.eigvals(self.A - self.B @ self.kmpc))))

    def step(self, x, r):
        dx = np.zeros_like(x) if self.x_prev is None else x - self.x_prev
        x_aug = np.concatenate([dx, self.Cm @ x])
        Rs = np.tile(r, self.np_)
        dU = np.linalg.solve(self.H, self.Phi.T @ self.Q @ (Rs - self.F @ x_aug))
        u = self.u_prev + dU[: self.m]
        self.x_prev, self.u_prev = x.copy(), u
        return u


def coupled():
    q, r = COUPLED["weights"]["outputs"], COUPLED["weights"]["du"]
    mpc = Unconstrained(COUPLED_A, COUPLED_B, COUPLED_C, 20, 3, q, r)
    x = np.array([0.2, -0.1, 0.05])
    rows = []
    for k in range(60):
        reference = np.array([1.0, -0.5]) if k >= 5 else np.zeros(2)
        u = mpc.step(x, reference)
        rows.append({"state": x.tolist(), "u": u.tolist()})
        x = COUPLED_A @ x + COUPLED_B @ u
    return mpc, rows


def cart():
    A, B = paper.linearised()
    Cm = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    Am, Bm, *_ = cont2discrete((A, B.reshape(4, 1), Cm, np.zeros((2, 1))), CART["ts"], method="zoh")
    mpc = Unconstrained(Am, Bm, Cm, 20, 3, CART["weights"]["outputs"], [CART["rw"]])
    x = np.array([0.0, 0.0, 0.05, 0.0])
    rows = []
    for k in range(80):
        reference = np.array([1.0 if k >= 10 else 0.0, 0.0])
        u = mpc.step(x, reference)
        rows.append({"state": x.tolist(), "u": u.tolist()})
        x = paper.rk4(x, u[0], CART["ts"], 10)
    return mpc, rows


def entry(config, mpc, rows):
    return {
        "config": config,
        "f": mpc.F.tolist(), "phi": mpc.Phi.tolist(),
        "ky": mpc.ky.tolist(), "kmpc": mpc.kmpc.tolist(),
        "spectral_radius": mpc.spectral_radius(),
        "open_loop_radius": float(max(abs(np.linalg.eigvals(mpc.Am)))),
        "closed_loop": rows,
    }


def derive():
    return {
        "generated_by": "tests/reference/derive_mimo.py",
        "coupled": entry(COUPLED, *coupled()),
        "cart_x_theta": entry(CART, *cart()),
    }


def tolerances():
    """--check's tolerances (reproducibility.py): each plant's gains and closed loop come
    through solves with its Hessian H = Phi^T Q Phi + R; the rest (F, Phi, the radii,
    the config) is DIRECT. The closed loop's spectral radius stays DIRECT although it
    is an eigenvalue of A - B K_mpc: the direction in which the ill-conditioned H lets
    K_mpc err barely moves it (with --perturb 1e-15: 3e-14, against 1e-10 in K_mpc)."""
    table = []
    for name, (mpc, _) in (("coupled", coupled()), ("cart_x_theta", cart())):
        solved = through(mpc.H)
        table += [(f"{name}/{key}", solved) for key in ("ky", "kmpc", "closed_loop/*")]
    return table


def main():
    write_or_check(OUT, derive(), tolerances())


if __name__ == "__main__":
    main()
