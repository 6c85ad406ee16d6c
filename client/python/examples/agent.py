#!/usr/bin/env python3
"""An edge agent in Python: the paper's constrained experiment, closed loop against zmpc.

Copy this file to connect your own cart: replace `advance()` by "apply the force for one
period, then read the sensors". Everything else stays.

    python agent.py --connect tcp/127.0.0.1:7447 --session cart-py --mode stream
    python agent.py --measure x,theta --quantise 2e-5,0.0015     # encoders only

Each sample: measure, send the Measurement, wait for the Command up to half a period.
If it does not come (ZmpcTimeout), fall back: first the rest of the last command's
u_plan, then the local gain law from the session's gains.

With --measure the cart reports only those states, rounded to its encoders' steps
(--quantise), and the server estimates the rest: the session gets a Kalman filter on
them, whose measurement noise is each step's q^2/12. The gain law then runs on the last
Command's state_estimate, one period old.
"""
import argparse
import math
import time

from zmpc import Client, FallbackLaw, ZmpcTimeout

TS, STEPS, SUBSTEPS = 0.1, 150, 10
STATE_NAMES = ["x", "xdot", "theta", "thetadot"]
# The paper's cart (Table I): M, m, l, I (about the pivot), f, C, g.
M, m, l, I, f, C, g = 4.0, 0.36, 0.42, 0.08433, 6.5, 0.00652, 9.81


def derivative(s, force):
    """The nonlinear equations (5)-(6), solved for the accelerations."""
    _, x_dot, theta, theta_dot = s
    coupling = m * l * math.cos(theta)
    rhs_cart = force - f * x_dot + m * l * theta_dot * theta_dot * math.sin(theta)
    rhs_pendulum = m * l * g * math.sin(theta) - C * theta_dot
    det = (M + m) * I - coupling * coupling
    return [x_dot, (I * rhs_cart - coupling * rhs_pendulum) / det, theta_dot,
            ((M + m) * rhs_pendulum - coupling * rhs_cart) / det]


def advance(s, force):
    """Hold `force` for one period: classic RK4 with SUBSTEPS steps."""
    dt = TS / SUBSTEPS
    for _ in range(SUBSTEPS):
        k1 = derivative(s, force)
        k2 = derivative([x + k * (dt / 2) for x, k in zip(s, k1)], force)
        k3 = derivative([x + k * (dt / 2) for x, k in zip(s, k2)], force)
        k4 = derivative([x + k * dt for x, k in zip(s, k3)], force)
        s = [x + dt / 6 * (a + 2 * b + 2 * c + d) for x, a, b, c, d in zip(s, k1, k2, k3, k4)]
    return s


def quantised(value, step):
    """`value` rounded to a multiple of `step`, halves away from zero."""
    return math.copysign(math.floor(abs(value) / step + 0.5), value) * step if step > 0 else value


def run(client, session_id, mode="stream", steps=STEPS, deadline=TS / 2, measure=None, quantise=None):
    """Runs the experiment; returns one dict per sample (k, t, r, state, u, source, rtt,
    and with `measure` the server's estimate).

    `deadline` (s) is how long each sample waits for its command before falling back.
    `measure` lists the state indices the cart reports (None: the full state), each
    rounded to its `quantise` step.
    """
    config = {"constraints": {"du": [-10, 10]}}
    if measure is not None:
        steps_of = quantise or [0.0] * len(measure)
        estimator = {"kind": "kalman", "measured": list(measure)}
        if all(q > 0 for q in steps_of):
            estimator["measurement_noise"] = [q * q / 12.0 for q in steps_of]
        config["estimator"] = estimator
    info = client.configure(session_id, config)
    law = FallbackLaw.from_session_info(info)
    stream = client.stream(session_id) if mode == "stream" else None
    state, previous_state, u_applied, plan, rows = [0.0] * 4, None, None, [], []
    estimate = None
    for k in range(steps):
        t = k * TS
        r = 1.0 if t >= 1.0 - 1e-9 * TS else 0.0  # a 1 m step at t = 1 s
        reading = {"state": state}
        if measure is not None:
            reading = {"measured": [quantised(state[i], q) for i, q in zip(measure, steps_of)]}
        sent = time.perf_counter()
        try:
            if stream is not None:
                stream.send(reference=r, seq=k + 1, u_applied=u_applied, t=t, **reading)
                command = stream.recv(timeout=deadline)
            else:
                command = client.step(session_id, reference=r, seq=k + 1, u_applied=u_applied, t=t,
                                      timeout=deadline, **reading)
            u, source, plan = command.u, command.status, command.u_plan[1:]
            previous_estimate, estimate = estimate, command.state_estimate
        except ZmpcTimeout:
            if plan:
                u, source = plan.pop(0), "fallback_plan"
            elif measure is None:
                u, source = law.control(state, previous_state, u_applied or 0.0, r), "fallback_law"
            else:
                u, source = law.control(estimate, previous_estimate, u_applied or 0.0, r), "fallback_law"
        rtt = time.perf_counter() - sent
        rows.append({"k": k, "t": t, "r": r, "state": state, "u": u, "source": source, "rtt": rtt,
                     "estimate": estimate})
        previous_state, u_applied = state, u
        state = advance(state, u)
    if stream is not None:
        stream.close()
    return rows


def summary(rows):
    """The Rust agent's summary lines."""
    rms = math.sqrt(sum((row["r"] - row["state"][0]) ** 2 for row in rows) / len(rows))
    rtts = sorted(row["rtt"] for row in rows if not row["source"].startswith("fallback"))
    plan = sum(row["source"] == "fallback_plan" for row in rows)
    law = sum(row["source"] == "fallback_law" for row in rows)
    lines = [
        f"steps              {len(rows)}",
        f"tracking RMS       {rms:.4f} m",
        f"final position     {rows[-1]['state'][0]:.4f} m",
        f"max |theta|        {max(abs(row['state'][2]) for row in rows):.4f} rad",
        f"max |u|            {max(abs(row['u']) for row in rows):.3f} N",
        f"fallbacks          plan buffer {plan}, gain law {law}",
    ]
    if rtts:
        p50, p99 = rtts[len(rtts) // 2], rtts[min(len(rtts) - 1, round(0.99 * (len(rtts) - 1)))]
        lines.append(f"round trip         p50 {p50 * 1e6:.0f} µs, p99 {p99 * 1e6:.0f} µs over {len(rtts)} commands")
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447")
    parser.add_argument("--session", default="cart-py")
    parser.add_argument("--mode", choices=["stream", "step"], default="stream")
    parser.add_argument("--measure", help="the states the cart reports, by name or index: x,theta")
    parser.add_argument("--quantise", help="their encoders' steps: 2e-5,0.0015")
    args = parser.parse_args()
    measure = None
    if args.measure:
        measure = [STATE_NAMES.index(name) if name in STATE_NAMES else int(name) for name in args.measure.split(",")]
    quantise = [float(q) for q in args.quantise.split(",")] if args.quantise else None
    with Client(args.connect) as client:
        print(summary(run(client, args.session, args.mode, measure=measure, quantise=quantise)))


if __name__ == "__main__":
    main()
