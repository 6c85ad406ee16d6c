#!/usr/bin/env python3
"""A bridge for `zmpc-agent run --plant exec:CMD` that simulates the paper's cart.

It speaks the agent's JSON line protocol (docs/protocol.md, "Plant bridge"):
  1. print {"state": [x, xdot, theta, thetadot]} with the state at start;
  2. for every {"u": F} line read, hold F for one period, then print the next state;
  3. exit when stdin closes.
A bridge for a real cart keeps this loop and replaces `advance` by "apply the force,
wait one period, read the sensors".

Usage: sim_cart.py [--ts 0.1] [--substeps 10] [--x0 0,0,0,0]
"""
import argparse
import json
import math
import sys

# Table I of the paper.
M, m, l, I, f, C, g = 4.0, 0.36, 0.42, 0.08433, 6.5, 0.00652, 9.81


def derivative(s, force):
    _, x_dot, theta, theta_dot = s
    coupling = m * l * math.cos(theta)
    rhs_cart = force - f * x_dot + m * l * theta_dot**2 * math.sin(theta)
    rhs_pendulum = m * l * g * math.sin(theta) - C * theta_dot
    det = (M + m) * I - coupling**2
    return [x_dot, (I * rhs_cart - coupling * rhs_pendulum) / det, theta_dot,
            ((M + m) * rhs_pendulum - coupling * rhs_cart) / det]


def advance(s, force, ts, substeps):
    dt = ts / substeps
    for _ in range(substeps):
        k1 = derivative(s, force)
        k2 = derivative([a + dt / 2 * b for a, b in zip(s, k1)], force)
        k3 = derivative([a + dt / 2 * b for a, b in zip(s, k2)], force)
        k4 = derivative([a + dt * b for a, b in zip(s, k3)], force)
        s = [a + dt / 6 * (p + 2 * q + 2 * r + w) for a, p, q, r, w in zip(s, k1, k2, k3, k4)]
    return s


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--ts", type=float, default=0.1)
    parser.add_argument("--substeps", type=int, default=10)
    parser.add_argument("--x0", default="0,0,0,0")
    args = parser.parse_args()
    state = [float(v) for v in args.x0.split(",")]
    print(json.dumps({"state": state}), flush=True)
    for line in sys.stdin:
        force = json.loads(line)["u"]
        state = advance(state, force, args.ts, args.substeps)
        print(json.dumps({"state": state}), flush=True)


if __name__ == "__main__":
    main()
