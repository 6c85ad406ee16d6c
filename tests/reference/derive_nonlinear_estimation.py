#!/usr/bin/env python3
"""Independent derivation of the extended Kalman filter of a nonlinear session.

Run:  python tests/reference/derive_nonlinear_estimation.py           (rewrites nonlinear_estimation_reference.json)
      python tests/reference/derive_nonlinear_estimation.py --check   (fails if the file is stale)

Nothing here is shared with the Rust code. The filter is written from its statement
(docs/control.md, "Estimation on the nonlinear model"): the augmented state
xi = [x, x', theta, theta', d], d a constant force disturbance, predicted through the
RK4 map of equations (5)-(6) (4 substeps of a 0.05 s sample, CasADi's symbolic
algebra) with the Jacobian A_e that CasADi's automatic differentiation gives, and
corrected with the joint update of both measured values:

  xi- = [phi(s, u + d); d],  P- = A_e P A_e' + Q_w
  S = C P- C' + R,  K = P- C' S^-1,  xi = xi- + K (z - C xi-),  P = (I - K C) P- (I - K C)' + K R K'

P starts at P0, scipy's solution of the filter DARE on phi's upright linearisation.
The noises are a session's defaults: Q_w = diag(1e-8, 1e-6, 1e-8, 1e-4, 0.01) per
sample, R the encoders' q^2/12 (20 um on x, 4096 counts a revolution on theta).

The run: the cart at rest with the pendulum hanging, pushed by a 0.8 Hz sinusoid of
15 N, while the track pushes it with 2 N more than commanded (the disturbance the
filter is to find); the plant is RK4 with 10 substeps a sample, the measurements its
x and theta with normal noise of the encoders' variance (numpy's PCG64, seed 29). The
file holds the commanded forces, the measurements, and after each correction the
estimate, the covariance's diagonal and each value's NIS; the last covariance whole.
"""
import math
import pathlib
import sys

import casadi as ca
import numpy as np
from scipy.linalg import solve_discrete_are

from derive_nonlinear import PARAMS, PLANT_SUBSTEPS, SUBSTEPS, TS, dynamics, rk4
from reproducibility import DIRECT, perturbed, write_or_check

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE / "nonlinear_estimation_reference.json"

SAMPLES = 120
MEASURED = [0, 2]
PROCESS_NOISE = [1e-8, 1e-6, 1e-8, 1e-4, 0.01]
MEASUREMENT_NOISE = [(2e-5) ** 2 / 12, (2 * math.pi / 4096) ** 2 / 12]
DISTURBANCE = 2.0
SEED = 29


def forces():
    return [15.0 * math.sin(2 * math.pi * 0.8 * k * TS) for k in range(SAMPLES)]


def derive():
    params = dict(zip(PARAMS, perturbed(list(PARAMS.values()))))
    phi = rk4(dynamics(params), SUBSTEPS, TS)
    plant = rk4(dynamics(params), PLANT_SUBSTEPS, TS)
    xi, F = ca.SX.sym("xi", 5), ca.SX.sym("F")
    predicted = ca.vertcat(phi(xi[:4], F + xi[4]), xi[4])
    predict = ca.Function("predict", [xi, F], [predicted, ca.jacobian(predicted, xi)])

    C = np.zeros((len(MEASURED), 5))
    for row, index in enumerate(MEASURED):
        C[row, index] = 1.0
    Q_w, R = np.diag(PROCESS_NOISE), np.diag(MEASUREMENT_NOISE)
    _, A_upright = predict(np.zeros(5), 0.0)
    P0 = solve_discrete_are(np.array(A_upright).T, C.T, Q_w, R)

    us = forces()
    rng = np.random.default_rng(SEED)
    s = np.array([0.0, 0.0, math.pi, 0.0])
    measurements, estimates, variances, nis = [], [], [], []
    for k in range(SAMPLES):
        z = s[MEASURED] + np.sqrt(MEASUREMENT_NOISE) * rng.standard_normal(len(MEASURED))
        if k == 0:
            x = np.zeros(5)
            x[MEASURED] = z
            P = P0.copy()
        else:
            x, A_e = predict(x, us[k - 1])
            x, A_e = np.array(x).ravel(), np.array(A_e)
            P = A_e @ P @ A_e.T + Q_w
        S = C @ P @ C.T + R
        K = P @ C.T @ np.linalg.inv(S)
        innovation = z - C @ x
        x = x + K @ innovation
        I_KC = np.eye(5) - K @ C
        P = I_KC @ P @ I_KC.T + K @ R @ K.T
        measurements.append(z.tolist())
        estimates.append(x.tolist())
        variances.append(np.diag(P).tolist())
        nis.append((innovation**2 / np.diag(S)).tolist())
        s = np.array(plant(s, us[k] + DISTURBANCE)).ravel()
    return {
        "problem": {
            "ts": TS,
            "substeps": SUBSTEPS,
            "measured": MEASURED,
            "process_noise": PROCESS_NOISE,
            "measurement_noise": MEASUREMENT_NOISE,
            "disturbance": DISTURBANCE,
        },
        "initial_covariance": P0.tolist(),
        "forces": us,
        "measured": measurements,
        "estimates": estimates,
        "variances": variances,
        "nis": nis,
        "final_covariance": P.tolist(),
    }


def main():
    # P0 solves a DARE that moves its solution 200 times its inputs' change: with inputs
    # perturbed by 1e-15, P0's largest entry (d's variance) moves 2e-13; the filter
    # carries P0 through every sample, so the covariances get 1e-12. The estimates and
    # the NIS come through 120 joint updates (S's condition number below 1e3) and the
    # RK4 map around the stable hanging equilibrium: 1e-10 and 1e-8.
    tolerances = [
        ("initial_covariance", 1e-12),
        ("final_covariance", 1e-12),
        ("variances", 1e-12),
        ("estimates", 1e-10),
        ("nis", 1e-8),
        ("*", DIRECT),
    ]
    write_or_check(OUT, derive(), tolerances)


if __name__ == "__main__":
    main()
