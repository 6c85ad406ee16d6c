"""The Python client against the real zmpc-server."""

import csv
import json
import subprocess
import threading
import time

import pytest
import zenoh

from zmpc import Client, Command, FallbackLaw, SessionInfo, ZmpcError, ZmpcTimeout


def test_config_round_trip(server):
    config = {"np": 25, "rw": 0.002, "constraints": {"du": [-10, 10], "u": [-50, 50]}}
    with Client(server.endpoint) as client:
        info = client.configure("py-config", config)
        assert isinstance(info, SessionInfo)
        assert info.id == "py-config"
        assert info.config["np"] == 25 and info.config["constraints"]["u"] == [-50.0, 50.0]
        assert len(info.gains.kmpc) == 5 and info.spectral_radius < 1
        assert info.raw["config"] == info.config
        fetched = client.get_config("py-config")
        assert fetched == info.config
        # Every default is filled in.
        assert fetched["plant"]["cart_pendulum"]["cart_mass"] == 4.0
        assert fetched["solver"] == {"kind": "hildreth", "max_iterations": 38, "tolerance": 1e-7}


def rust_trajectory(binaries, tmp_path, scenario="paper-constrained"):
    """The Rust offline simulation of the same scenario, as CSV rows."""
    out = tmp_path / "rust.csv"
    subprocess.run(
        [str(binaries["agent"]), "simulate", "--scenario", str(scenario), "--out", str(out)],
        check=True, capture_output=True, timeout=60,
    )
    with out.open() as handle:
        return list(csv.DictReader(handle))


@pytest.mark.parametrize("mode", ["step", "stream"])
def test_paper_scenario_matches_the_rust_simulation(server, binaries, agent_module, tmp_path, mode):
    with Client(server.endpoint, timeout=2.0) as client:
        # A generous deadline: the comparison needs every command, even on a loaded machine.
        rows = agent_module.run(client, f"py-{mode}", mode=mode, deadline=2.0)
    expected = rust_trajectory(binaries, tmp_path)
    assert len(rows) == len(expected) == 150
    for row, reference in zip(rows, expected):
        assert not row["source"].startswith("fallback"), f"k={row['k']} fell back"
        assert row["source"] == reference["status"]
        assert abs(row["u"] - float(reference["u"])) <= 1e-9, (row["k"], row["u"], reference["u"])
        for value, column in zip(row["state"], ["x", "xdot", "theta", "thetadot"]):
            assert abs(value - float(reference[column])) <= 1e-9, (row["k"], column)
    print(agent_module.summary(rows))


@pytest.mark.parametrize("low_latency", [True, False])
def test_low_latency_server_serves_low_latency_and_ordinary_clients(low_latency_server, binaries, agent_module, tmp_path, low_latency):
    expected = rust_trajectory(binaries, tmp_path)
    with Client(low_latency_server.endpoint, timeout=2.0, low_latency=low_latency) as client:
        for mode in ["step", "stream"]:
            rows = agent_module.run(client, f"py-{mode}-{low_latency}", mode=mode, deadline=2.0)
            assert len(rows) == len(expected) == 150
            for row, reference in zip(rows, expected):
                assert not row["source"].startswith("fallback"), f"{mode} k={row['k']} fell back"
                assert abs(row["u"] - float(reference["u"])) <= 1e-9, (mode, row["k"], row["u"], reference["u"])


def test_stream_delivers_to_a_callback(server):
    received = []
    with Client(server.endpoint) as client:
        client.configure("py-callback", {})
        arrived = threading.Event()

        def on_command(reply):
            received.append(reply)
            arrived.set()

        # The subscriber is declared on the same link before the put, so the router
        # knows it before the server publishes the answer.
        stream = client.stream("py-callback", callback=on_command)
        seq = stream.send([0.0, 0.0, 0.01, 0.0], 0.0)
        assert arrived.wait(5), "no command delivered to the callback"
        stream.close()
    assert isinstance(received[0], Command) and received[0].seq == seq


def test_recv_returns_the_newest_command_of_those_queued(server):
    with Client(server.endpoint) as client:
        client.configure("py-queued", {})
        with client.stream("py-queued") as stream:
            for _ in range(10):
                last = stream.send([0.0, 0.0, 0.01, 0.0], 0.0)
            # Let every Command arrive before receiving: the older ones wait in the queue.
            deadline = time.monotonic() + 5
            while stream._replies.qsize() < 10 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert stream._replies.qsize() == 10
            assert stream.recv(timeout=5).seq == last == 10
            with pytest.raises(ZmpcTimeout):
                stream.recv(timeout=0.2)


def test_a_non_finite_number_is_refused_before_anything_is_sent(server):
    with Client(server.endpoint) as client:
        client.configure("py-nan", {})
        refused = (([0.0, float("nan"), 0.0, 0.0], 0.0), ([0.0] * 4, float("inf")),
                   ([0.0] * 4, [[0.0]] * 19 + [[float("-inf")]]))
        for seq, (state, reference) in enumerate(refused, start=5):
            with pytest.raises(ValueError, match="not finite"):
                client.step("py-nan", state, reference, seq=seq)
        with client.stream("py-nan") as stream:
            with pytest.raises(ValueError, match="not finite"):
                stream.send([0.0] * 4, 0.0, seq=8, u_applied=float("nan"))
            with pytest.raises(ZmpcTimeout):
                stream.recv(timeout=0.3)
        # Nothing reached the server: had seq 5 to 8, seq 1 would be stale.
        assert client.step("py-nan", [0.0, 0.0, 0.01, 0.0], 0.0, seq=1).seq == 1


def test_steps_of_more_sessions_than_queriers_kept(server):
    with Client(server.endpoint) as client:
        client._QUERIERS = 2
        for session in ("py-q-a", "py-q-b", "py-q-c"):
            client.configure(session, {})
        for round_ in range(1, 4):
            for session in ("py-q-a", "py-q-b", "py-q-c"):
                assert client.step(session, [0.0, 0.0, 0.01, 0.0], 0.0).seq == round_
                assert len(client._queriers) <= 2
        # Another timeout is another querier, with the same session's seq.
        assert client.step("py-q-a", [0.0, 0.0, 0.01, 0.0], 0.0, timeout=2.5).seq == 4
        assert ("zmpc/session/py-q-a/step", 2.5) in client._queriers


def error_code_of(call):
    with pytest.raises(ZmpcError) as raised:
        call()
    return raised.value


def test_each_error_code_arrives_as_zmpc_error(server):
    with Client(server.endpoint) as client:
        error = error_code_of(lambda: client.configure("py-errors", {"nc": 0}))
        assert error.code == "bad_config" and "nc" in error.message
        error = error_code_of(lambda: client.configure("py-errors", {"horizon": 3}))
        assert error.code == "bad_request" and "horizon" in error.message
        error = error_code_of(lambda: client.step("nobody", [0, 0, 0, 0], 0.0))
        assert error.code == "unknown_session"
        client.configure("py-errors", {})
        error = error_code_of(lambda: client.step("py-errors", [0, 0, 0], 0.0, seq=1))
        assert error.code == "bad_measurement" and error.message == "state must hold 4 finite numbers, got 3"
        assert error.seq == 1
        client.step("py-errors", [0, 0, 0, 0], 0.0, seq=5)
        error = error_code_of(lambda: client.step("py-errors", [0, 0, 0, 0], 0.0, seq=4))
        assert error.code == "stale_measurement"
        # The same errors on the streaming path.
        with client.stream("py-errors") as stream:
            stream.send([0, 0], 0.0, seq=6)
            error = error_code_of(lambda: stream.recv(timeout=5))
            assert error.code == "bad_measurement"
        # After all that the session still serves, from seq 6 on.
        assert client.step("py-errors", [0, 0, 0.01, 0], 0.0).seq == 7


def test_timeout_is_zmpc_timeout_not_zmpc_error(server):
    held = []
    # A queryable that never answers: the client must time out.
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([server.endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(config) as silent:
        queryable = silent.declare_queryable("hang/session/slow/step", held.append)
        with Client(server.endpoint, prefix="hang") as client:
            # Wait (bounded) until the router routes queries to the silent queryable.
            deadline = time.monotonic() + 10
            while not held and time.monotonic() < deadline:
                with pytest.raises(ZmpcTimeout):
                    client.step("slow", [0, 0, 0, 0], 0.0, timeout=0.1)
            assert held, "the silent queryable never received a query"
            started = time.monotonic()
            with pytest.raises(ZmpcTimeout):
                client.step("slow", [0, 0, 0, 0], 0.0, timeout=0.3)
            assert time.monotonic() - started >= 0.25
            # No server at all on a prefix: also a timeout, where the caller falls back.
            with pytest.raises(ZmpcTimeout):
                Client.step(client, "nobody-here", [0, 0, 0, 0], 0.0, timeout=0.3)
        for query in held:
            query.drop()
        queryable.undeclare()
    assert not issubclass(ZmpcTimeout, ZmpcError)


def test_fallback_law_matches_the_unconstrained_controller(server):
    with Client(server.endpoint) as client:
        info = client.configure("py-law", {"constraints": {}})
        law = FallbackLaw.from_session_info(info)
        previous, state = [0.1, -0.2, 0.03, 0.1], [0.12, -0.15, 0.02, 0.05]
        client.step("py-law", previous, 0.0, u_applied=0.5)
        command = client.step("py-law", state, 1.0, u_applied=1.5)
    local = law.control(state, previous, 1.5, 1.0)
    assert abs(command.u - local) <= 1e-9 * max(1.0, abs(command.u))


COUPLED = {
    "plant": {"state_space": {"a": [[1.1, 0.2, 0.0], [0.0, 0.8, 0.1], [0.3, 0.0, 0.7]],
                              "b": [[0.5, 0.1], [0.0, 0.4], [0.2, 0.6]],
                              "c": [[1, 0, 0], [0, 0, 1]], "discrete": True}},
    "weights": {"outputs": [1, 2], "du": [0.05, 0.1]},
    "constraints": {"u": [[-1.2, 1.2], [-0.8, 0.8]]},
}


def test_several_inputs_and_outputs_and_a_tune_that_keeps_the_seq(server):
    with Client(server.endpoint) as client:
        info = client.configure("py-mimo", COUPLED)
        assert len(info.gains.ky) == 2 and len(info.gains.ky[0]) == 2
        assert len(info.gains.kmpc) == 2 and len(info.gains.kmpc[0]) == 5
        first = client.step("py-mimo", [0.2, -0.1, 0.05], [1.0, -0.5])
        assert first.seq == 1 and len(first.u) == 2 and len(first.u_plan) == 3 and len(first.u_plan[0]) == 2
        assert all(-1.2 <= u <= 1.2 for u in [row[0] for row in first.u_plan])
        second = client.step("py-mimo", [0.2, -0.1, 0.05], [[1.0, -0.5]] * 20, u_applied=[0.1, -0.1])
        assert second.seq == 2
        tuned = client.tune("py-mimo", {"weights": {"du": [0.5, 0.5]}})
        assert tuned.config["weights"]["du"] == [0.5, 0.5] and tuned.config["weights"]["outputs"] == [1.0, 2.0]
        assert tuned.gains.ky != info.gains.ky
        third = client.step("py-mimo", [0.25, -0.1, 0.06], [1.0, -0.5])
        assert third.seq == 3, "a tune keeps the seq"
        with pytest.raises(ZmpcError) as refused:
            client.tune("py-mimo", {"np": 30})
        assert refused.value.code == "bad_config" and "np" in str(refused.value)
        with pytest.raises(ZmpcError) as refused:
            client.step("py-mimo", [0.25, -0.1, 0.06], 1.0)
        assert refused.value.code == "bad_measurement"


def test_fallback_law_of_two_inputs_matches_the_unconstrained_controller(server):
    config = dict(COUPLED, constraints={})
    with Client(server.endpoint) as client:
        info = client.configure("py-law-mimo", config)
        law = FallbackLaw.from_session_info(info)
        previous, state = [0.1, -0.2, 0.3], [0.12, -0.15, 0.25]
        client.step("py-law-mimo", previous, [0.0, 0.0], u_applied=[0.5, 0.1])
        command = client.step("py-law-mimo", state, [1.0, -0.5], u_applied=[0.5, 0.1])
    local = law.control(state, previous, [0.5, 0.1], [1.0, -0.5])
    assert len(local) == 2
    for a, b in zip(command.u, local):
        assert abs(a - b) <= 1e-9 * max(1.0, abs(a))


@pytest.mark.parametrize("mode", ["step", "stream"])
def test_measured_mode_matches_the_rust_simulation(server, binaries, agent_module, tmp_path, mode):
    """Only x and theta, on 20 um and 4096-count encoders: the server's estimate drives the
    same forces as the Rust simulation of that sensor."""
    scenario = tmp_path / "encoders.json"
    scenario.write_text(json.dumps({
        "session": {"constraints": {"du": [-10, 10]}},
        "measurement": {"measured": [0, 2], "quantise": [2e-5, 0.0015]},
    }))
    with Client(server.endpoint, timeout=2.0) as client:
        rows = agent_module.run(client, f"py-measured-{mode}", mode=mode, deadline=2.0,
                                measure=[0, 2], quantise=[2e-5, 0.0015])
    expected = rust_trajectory(binaries, tmp_path, scenario)
    assert len(rows) == len(expected) == 150
    for row, reference in zip(rows, expected):
        assert not row["source"].startswith("fallback"), f"k={row['k']} fell back"
        assert abs(row["u"] - float(reference["u"])) <= 1e-9, (row["k"], row["u"], reference["u"])
        for i, value in enumerate(row["estimate"]):
            assert abs(value - float(reference[f"xhat{i}"])) <= 1e-9, (row["k"], i)
    assert abs(rows[-1]["state"][0] - 1.0) < 1e-2


def test_a_session_with_an_estimator_refuses_a_full_state(server):
    with Client(server.endpoint) as client:
        client.configure("py-estimator", {"estimator": {"kind": "kalman", "measured": [0, 2]}})
        command = client.step("py-estimator", measured=[0.0, 0.01], reference=0.0)
        assert command.state_estimate == [0.0, 0.0, 0.01, 0.0] and command.slack is None
        with pytest.raises(ZmpcError) as refused:
            client.step("py-estimator", [0.0, 0.0, 0.01, 0.0], 0.0)
        assert refused.value.code == "bad_measurement"
        with pytest.raises(TypeError):
            client.step("py-estimator", reference=0.0)
