"""A Python edge drives the nonlinear swing-up by stream against the real zmpc-server.

The plant is the paper's equations (5)-(6) integrated here by RK4 (10 steps a sample),
independently of the Rust code; the client sends each sample's state and applies the
Command's force, as a lab cart's Python driver would.
"""

import math

from zmpc import Client

# Table I of the paper.
M, m, l, I, f, C, g = 4.0, 0.36, 0.42, 0.08433, 6.5, 0.00652, 9.81
TS = 0.05


def derivative(s, force):
    _, xd, th, thd = s
    a = force - f * xd + m * l * thd * thd * math.sin(th)
    b = m * l * g * math.sin(th) - C * thd
    c = m * l * math.cos(th)
    det = (M + m) * I - c * c
    return [xd, (I * a - c * b) / det, thd, ((M + m) * b - c * a) / det]


def advance(s, force, substeps=10):
    h = TS / substeps
    for _ in range(substeps):
        k1 = derivative(s, force)
        k2 = derivative([x + h / 2 * k for x, k in zip(s, k1)], force)
        k3 = derivative([x + h / 2 * k for x, k in zip(s, k2)], force)
        k4 = derivative([x + h * k for x, k in zip(s, k3)], force)
        s = [x + h / 6 * (a + 2 * b + 2 * c_ + d) for x, a, b, c_, d in zip(s, k1, k2, k3, k4)]
    return s


def test_python_client_swings_the_pendulum_up_by_stream(server):
    with Client(server.endpoint, timeout=5.0) as client:
        info = client.configure("py-swing-up", {"plant": {"cart_pendulum": {}}, "nonlinear": {}})
        assert info.config["ts"] == TS and info.config["nonlinear"]["horizon"] == 60
        state, states, forces = [0.0, 0.0, math.pi, 0.0], [], []
        with client.stream("py-swing-up") as stream:
            for _ in range(160):
                seq = stream.send(state, 0.0)
                command = stream.recv(timeout=5.0)
                assert command.seq == seq
                assert len(command.u_plan) == 60 and command.kkt is not None
                states.append(state)
                forces.append(command.u)
                state = advance(state, command.u)
    up = next(k for k in range(160) if all(abs(s[2]) < 0.05 for s in states[k:])) * TS
    settled = next(k for k in range(160) if all(abs(s[2]) < 0.05 and abs(s[0]) < 0.01 for s in states[k:])) * TS
    assert up <= 5.0, f"up at {up} s"
    assert settled <= 6.0, f"settled at {settled} s"
    assert max(abs(s[0]) for s in states) <= 0.82
    assert max(abs(u) for u in forces) <= 40.0
