#!/usr/bin/env python3
"""Independent derivation of the model plants' values and Jacobians, for the Rust
model language (zmpc-model) to be compared with.

Run:  python tests/reference/derive_models.py            (rewrites models_reference.json)
      python tests/reference/derive_models.py --check    (fails if the file is stale)

Nothing here reads the models' JSON files or their expressions: each plant is written
again from its physics in CasADi's symbolic algebra, and CasADi differentiates it.
- cart-pendulum: the paper's equations (5)-(6) as two implicit equations in the
  accelerations, solved by CasADi (the model file writes their closed-form solution),
  Table I's parameters.

The file holds, for each model, twelve points (a state and an input drawn from a seeded
generator over a wide range) with f, df/dx (by rows) and df/du (by rows) there.
"""
import pathlib

import casadi as ca
import numpy as np

from reproducibility import DIRECT, write_or_check

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE / "models_reference.json"
POINTS = 12


def cart_pendulum():
    """(5)-(6) of the paper, solved for x'' and theta'' by CasADi; Table I."""
    M, m, l, I, f, C, g = 4.0, 0.36, 0.42, 0.08433, 6.5, 0.00652, 9.81
    s, u = ca.SX.sym("s", 4), ca.SX.sym("u", 1)
    xd, th, thd, F = s[1], s[2], s[3], u[0]
    xdd, thdd = ca.SX.sym("xdd"), ca.SX.sym("thdd")
    eq5 = (M + m) * xdd + f * xd + m * l * (thdd * ca.cos(th) - thd**2 * ca.sin(th)) - F
    eq6 = I * thdd + C * thd - m * l * g * ca.sin(th) + m * l * xdd * ca.cos(th)
    unknowns = ca.vertcat(xdd, thdd)
    residual = ca.vertcat(eq5, eq6)
    accelerations = -ca.solve(ca.jacobian(residual, unknowns), ca.substitute(residual, unknowns, ca.DM.zeros(2)))
    rhs = ca.vertcat(xd, accelerations[0], thd, accelerations[1])
    ranges = dict(states=[1.0, 3.0, np.pi, 8.0], inputs=[40.0])
    return s, u, rhs, ranges


MODELS = {"cart-pendulum": cart_pendulum}


def derive():
    derived = {}
    for index, (name, build) in enumerate(MODELS.items()):
        s, u, rhs, ranges = build()
        function = ca.Function(name.replace("-", "_"), [s, u], [rhs, ca.jacobian(rhs, s), ca.jacobian(rhs, u)])
        generator = np.random.default_rng(20261222 + index)
        points = []
        for _ in range(POINTS):
            state = [float(generator.uniform(-r, r)) for r in ranges["states"]]
            inputs = [float(generator.uniform(-r, r)) for r in ranges["inputs"]]
            f, f_x, f_u = (np.array(value) for value in function(state, inputs))
            points.append(
                {
                    "state": state,
                    "input": inputs,
                    "f": f.ravel().tolist(),
                    "f_x": f_x.ravel().tolist(),
                    "f_u": f_u.ravel().tolist(),
                }
            )
        derived[name] = {"points": points}
    return derived


def main():
    # A handful of operations from the same inputs: the rounding of each machine's
    # libm and of CasADi's 2 x 2 solve, DIRECT's few eps.
    write_or_check(OUT, derive(), [("*", DIRECT)])


if __name__ == "__main__":
    main()
