"""zmpc.model_from_sympy and zmpc.model_from_casadi against the real zmpc-server, on
do-mpc's CSTR (Klatt and Engell): the reactor written here once in SymPy and once in
CasADi, independently of agent/scenarios/models/cstr.json; three sessions (the file's
model, SymPy's, CasADi's) with the file's nonlinear settings answer the same states
with the same Commands, and the plant integrated here reaches the set-point.
"""

import json
import math
import pathlib

import pytest

from zmpc import Client, ZmpcError, model_from_casadi, model_from_sympy

ROOT = pathlib.Path(__file__).resolve().parents[3]
SCENARIO = json.loads((ROOT / "agent/scenarios/models/cstr-setpoint.json").read_text())

# do-mpc's examples/CSTR/template_model.py.
VALUES = dict(
    K0_ab=1.287e12, K0_bc=1.287e12, K0_ad=9.043e9, E_A_ab=9758.3, E_A_bc=9758.3, E_A_ad=8560.0,
    H_R_ab=4.2, H_R_bc=-11.0, H_R_ad=-41.85, Rou=0.9342, Cp=3.01, Cp_k=2.0, A_R=0.215, V_R=10.01,
    m_k=5.0, T_in=130.0, K_w=4032.0, C_A0=5.1,
)


def cstr_rhs(c_a, c_b, t_r, t_k, feed, heat, p, exp):
    """dx/dt of the reactor in any algebra: `exp` is that algebra's exponential."""
    k_1 = p["K0_ab"] * exp(-p["E_A_ab"] / (t_r + 273.15))
    k_2 = p["K0_bc"] * exp(-p["E_A_bc"] / (t_r + 273.15))
    k_3 = p["K0_ad"] * exp(-p["E_A_ad"] / (t_r + 273.15))
    t_dif = t_r - t_k
    return [
        feed * (p["C_A0"] - c_a) - k_1 * c_a - k_3 * c_a**2,
        -feed * c_b + k_1 * c_a - k_2 * c_b,
        (k_1 * c_a * p["H_R_ab"] + k_2 * c_b * p["H_R_bc"] + k_3 * c_a**2 * p["H_R_ad"]) / (-p["Rou"] * p["Cp"])
        + feed * (p["T_in"] - t_r)
        + p["K_w"] * p["A_R"] * (-t_dif) / (p["Rou"] * p["Cp"] * p["V_R"]),
        (heat + p["K_w"] * p["A_R"] * t_dif) / (p["m_k"] * p["Cp_k"]),
    ]


def sympy_model():
    sympy = pytest.importorskip("sympy")
    states = sympy.symbols("C_a C_b T_R T_K")
    inputs = sympy.symbols("F Q_dot")
    parameters = {sympy.Symbol(name): value for name, value in VALUES.items()}
    by_name = {symbol.name: symbol for symbol in parameters}
    ode = cstr_rhs(*states, *inputs, by_name, sympy.exp)
    return model_from_sympy(states, inputs, ode, parameters)


def casadi_model():
    ca = pytest.importorskip("casadi")
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    ode = cstr_rhs(x[0], x[1], x[2], x[3], u[0], u[1], VALUES, ca.exp)
    f = ca.Function("cstr", [x, u], [ca.vertcat(*ode)])
    return model_from_casadi(f, states=["C_a", "C_b", "T_R", "T_K"], inputs=["F", "Q_dot"])


def session(model):
    config = json.loads(json.dumps(SCENARIO["session"]))
    config["plant"]["model"] = model
    return config


def advance(state, inputs, ts, substeps=10):
    def f(s):
        return cstr_rhs(*s, *inputs, VALUES, math.exp)

    h = ts / substeps
    for _ in range(substeps):
        k1 = f(state)
        k2 = f([x + h / 2 * k for x, k in zip(state, k1)])
        k3 = f([x + h / 2 * k for x, k in zip(state, k2)])
        k4 = f([x + h * k for x, k in zip(state, k3)])
        state = [x + h / 6 * (a + 2 * b + 2 * c + d) for x, a, b, c, d in zip(state, k1, k2, k3, k4)]
    return state


def test_the_converters_write_the_model_language():
    from_sympy, from_casadi = sympy_model(), casadi_model()
    for model in (from_sympy, from_casadi):
        assert model["states"] == ["C_a", "C_b", "T_R", "T_K"]
        assert model["inputs"] == ["F", "Q_dot"]
        assert list(model["ode"]) == model["states"]
        texts = list(model["definitions"].values()) + list(model["ode"].values())
        assert not any("**" in text for text in texts)
        assert any("exp(" in text for text in model["definitions"].values())
    # SymPy keeps the parameters as names, so that a tune can change them; CasADi's
    # graph has them folded into numbers.
    assert from_sympy["parameters"] == VALUES and from_casadi["parameters"] == {}
    # Shared subexpressions stay shared: each Arrhenius rate is one definition, not one
    # copy per equation that uses it.
    assert sum(text.count("exp(") for text in from_sympy["definitions"].values()) <= 3
    assert sum(text.count("exp(") for text in from_sympy["ode"].values()) == 0


def test_sympy_and_casadi_models_give_the_model_files_commands(server):
    models = {"file": SCENARIO["session"]["plant"]["model"], "sympy": sympy_model(), "casadi": casadi_model()}
    ts = SCENARIO["session"]["ts"]
    reference = [0.0, 0.6, 0.0, 0.0]
    with Client(server.endpoint, timeout=10.0) as client:
        for name, model in models.items():
            client.configure(f"cstr-{name}", session(model))
        state = SCENARIO["x0"]
        worst = 0.0
        for seq in range(1, 61):
            commands = {
                name: client.step(f"cstr-{name}", state=state, reference=reference, seq=seq) for name in models
            }
            file_u = commands["file"].u
            for name in ("sympy", "casadi"):
                for ours, theirs in zip(commands[name].u, file_u):
                    worst = max(worst, abs(ours - theirs) / max(1.0, abs(theirs)))
            state = advance(state, file_u, ts)
        print(f"largest relative difference of the three sessions' inputs: {worst:.1e}")
        assert worst <= 1e-10
        assert abs(state[1] - 0.6) < 0.005, state

        # A model the server refuses names the field, for a converted model as for any.
        broken = sympy_model()
        broken["ode"]["C_a"] = broken["ode"]["C_a"] + " + unknown_name"
        with pytest.raises(ZmpcError) as refused:
            client.configure("cstr-broken", session(broken))
        assert refused.value.code == "bad_config" and "plant.model.ode.C_a" in refused.value.message
