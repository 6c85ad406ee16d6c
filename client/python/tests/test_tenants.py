"""The tenant limits and TLS from Python, against the real zmpc-server: the codes of
the session quota and the step rate arrive as ZmpcError, and a Client on the deploy
files' mutual TLS drives a session while a client without the CA's certificate is
refused."""

import json
import subprocess

import pytest
import zenoh

from conftest import ROOT, Server
from zmpc import Client, ZmpcError

DEPLOY = ROOT / "deploy"


def test_quota_and_step_rate_arrive_as_zmpc_errors(binaries, tmp_path):
    # 1/ts = 10 steps per second: a step's debt takes 100 ms to repay, far longer than
    # four steps take even on a loaded machine.
    flags = ["--max-sessions", "1", "--step-burst", "2", "--step-rate-factor", "1"]
    server = Server(binaries["server"], tmp_path / "data", flags)
    try:
        with Client(server.endpoint) as client:
            client.configure("py-a", {})
            with pytest.raises(ZmpcError) as refused:
                client.configure("py-b", {})
            assert refused.value.code == "quota_exceeded"
            state = [0.0, 0.0, 0.02, 0.0]
            for _ in range(3):
                client.step("py-a", state, 1.0)
            with pytest.raises(ZmpcError) as limited:
                client.step("py-a", state, 1.0)
            assert limited.value.code == "rate_limited"
            assert limited.value.seq == 4
            assert "retry in" in limited.value.message
    finally:
        server.stop()


def make_certs(directory):
    subprocess.run(
        ["bash", str(DEPLOY / "tls" / "make-certs.sh"), "-o", str(directory), "--client", "cart-1"],
        check=True, capture_output=True, timeout=60,
    )


def tls_client_config(endpoint, ca_dir, client_dir=None):
    """deploy/agent-cart-1-mtls.json5, pointed at `endpoint` and the test certificates;
    without `client_dir`, no client certificate."""
    config = zenoh.Config.from_file(str(DEPLOY / "agent-cart-1-mtls.json5"))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca_dir / "ca.pem")))
    if client_dir is None:
        config.insert_json5("transport/link/tls/enable_mtls", "false")
    else:
        certificate, key = client_dir / "client-cart-1.pem", client_dir / "client-cart-1.key"
        config.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(certificate)))
        config.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(key)))
    return config


def test_mutual_tls_from_python(binaries, tmp_path):
    lab, other = tmp_path / "lab", tmp_path / "other"
    make_certs(lab)
    make_certs(other)
    tls = [
        f"transport/link/tls/{key}:{json.dumps(str(lab / name))}"
        for key, name in [("root_ca_certificate", "ca.pem"), ("listen_certificate", "router.pem"),
                          ("listen_private_key", "router.key")]
    ]
    extra = ["--zenoh-config", str(DEPLOY / "zenoh-router-mtls.json5")]
    for value in tls:
        extra += ["--zenoh-cfg", value]
    server = Server(binaries["server"], tmp_path / "data", extra, transport="tls")
    try:
        with Client(zenoh_config=tls_client_config(server.endpoint, lab, lab)) as client:
            info = client.configure("py-tls", {})
            assert info.id == "py-tls"
            command = client.step("py-tls", [0.0, 0.0, 0.02, 0.0], 1.0)
            assert command.seq == 1 and command.status in ("unconstrained", "optimal")
        for refused in [tls_client_config(server.endpoint, lab), tls_client_config(server.endpoint, lab, other)]:
            with pytest.raises(zenoh.ZError):
                Client(zenoh_config=refused)
    finally:
        server.stop()
