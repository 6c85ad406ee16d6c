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
- double-pendulum: do-mpc's double inverted pendulum on a cart (examples/DIP), its
  Euler-Lagrange equations solved for the accelerations by CasADi.
- cstr: do-mpc's CSTR example (Klatt and Engell's van de Vusse reactor), its mass and
  energy balances with the Arrhenius rates, at points around its operating region.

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
    ranges = dict(states=[(-1.0, 1.0), (-3.0, 3.0), (-np.pi, np.pi), (-8.0, 8.0)], inputs=[(-40.0, 40.0)])
    return s, u, rhs, ranges


def cstr():
    """A -> B -> C, 2A -> D in a jacketed tank: concentrations (mol/l), reactor and jacket
    temperatures (deg C); feed flow per volume (1/h) and jacket heat (kJ/h)."""
    s, u = ca.SX.sym("s", 4), ca.SX.sym("u", 2)
    c_a, c_b, t_r, t_k = s[0], s[1], s[2], s[3]
    feed, heat = u[0], u[1]
    kelvin = t_r + 273.15
    k1 = 1.287e12 * ca.exp(-9758.3 / kelvin)
    k2 = 1.287e12 * ca.exp(-9758.3 / kelvin)
    k3 = 9.043e9 * ca.exp(-8560.0 / kelvin)
    density, heat_capacity, jacket_capacity = 0.9342, 3.01, 2.0
    area, volume, jacket_mass, inflow_temperature, transfer = 0.215, 10.01, 5.0, 130.0, 4032.0
    feed_concentration = 5.1
    reaction_heat = (k1 * c_a * 4.2 + k2 * c_b * (-11.0) + k3 * c_a**2 * (-41.85)) / (-density * heat_capacity)
    rhs = ca.vertcat(
        feed * (feed_concentration - c_a) - k1 * c_a - k3 * c_a**2,
        -feed * c_b + k1 * c_a - k2 * c_b,
        reaction_heat + feed * (inflow_temperature - t_r)
        - transfer * area * (t_r - t_k) / (density * heat_capacity * volume),
        (heat + transfer * area * (t_r - t_k)) / (jacket_mass * jacket_capacity),
    )
    ranges = dict(states=[(0.1, 2.0), (0.1, 2.0), (50.0, 140.0), (50.0, 140.0)], inputs=[(5.0, 100.0), (-8500.0, 0.0)])
    return s, u, rhs, ranges


def double_pendulum():
    """do-mpc's double inverted pendulum on a cart (examples/DIP): cart 0.6 kg, two
    links of 0.2 kg and 0.5 m with their centres of mass at the middle and inertias
    m l^2 / 3 about them, angles from upright; the Euler-Lagrange equations, linear in
    the accelerations, solved by CasADi (the model file writes the solution by
    cofactors)."""
    m0, m1, m2, L1, L2, g = 0.6, 0.2, 0.2, 0.5, 0.5, 9.80665
    l1, l2 = L1 / 2, L2 / 2
    J1, J2 = m1 * l1**2 / 3, m2 * l2**2 / 3
    h1, h2, h3 = m0 + m1 + m2, m1 * l1 + m2 * L1, m2 * l2
    h4, h5, h6 = m1 * l1**2 + m2 * L1**2 + J1, m2 * l2 * L1, m2 * l2**2 + J2
    h7, h8 = (m1 * l1 + m2 * L1) * g, m2 * l2 * g
    s, u = ca.SX.sym("s", 6), ca.SX.sym("u", 1)
    th1, th2, w1, w2 = s[1], s[2], s[4], s[5]
    a = ca.SX.sym("a", 3)
    residual = ca.vertcat(
        h1 * a[0] + h2 * a[1] * ca.cos(th1) + h3 * a[2] * ca.cos(th2)
        - (h2 * w1**2 * ca.sin(th1) + h3 * w2**2 * ca.sin(th2) + u[0]),
        h2 * ca.cos(th1) * a[0] + h4 * a[1] + h5 * ca.cos(th1 - th2) * a[2]
        - (h7 * ca.sin(th1) - h5 * w2**2 * ca.sin(th1 - th2)),
        h3 * ca.cos(th2) * a[0] + h5 * ca.cos(th1 - th2) * a[1] + h6 * a[2]
        - (h5 * w1**2 * ca.sin(th1 - th2) + h8 * ca.sin(th2)),
    )
    accelerations = -ca.solve(ca.jacobian(residual, a), ca.substitute(residual, a, ca.DM.zeros(3)))
    rhs = ca.vertcat(s[3], s[4], s[5], accelerations)
    ranges = dict(
        states=[(-1.5, 1.5), (-np.pi, np.pi), (-np.pi, np.pi), (-3.0, 3.0), (-10.0, 10.0), (-10.0, 10.0)],
        inputs=[(-4.0, 4.0)],
    )
    return s, u, rhs, ranges


MODELS = {"cart-pendulum": cart_pendulum, "cstr": cstr, "double-pendulum": double_pendulum}


def derive():
    derived = {}
    for index, (name, build) in enumerate(MODELS.items()):
        s, u, rhs, ranges = build()
        function = ca.Function(name.replace("-", "_"), [s, u], [rhs, ca.jacobian(rhs, s), ca.jacobian(rhs, u)])
        generator = np.random.default_rng(20261222 + index)
        points = []
        for _ in range(POINTS):
            state = [float(generator.uniform(low, high)) for low, high in ranges["states"]]
            inputs = [float(generator.uniform(low, high)) for low, high in ranges["inputs"]]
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
