"""The Python client on a cluster's router mesh: given both routers, it keeps
stepping when the one it uses is killed."""

import time

import zmpc
from conftest import ROOT, Process, free_port

CLUSTER = ROOT / "deploy" / "cluster"


def test_the_client_survives_the_loss_of_a_router(binaries, tmp_path):
    ports = [free_port(), free_port()]
    endpoints = [f"tcp/127.0.0.1:{port}" for port in ports]
    routers = [
        Process(
            [binaries["router"], "--config", CLUSTER / file, "--listen", endpoints[i], "--connect", endpoints[1 - i]],
            "router ready",
        )
        for i, file in enumerate(["router-a.json5", "router-b.json5"])
    ]
    connect = [arg for endpoint in endpoints for arg in ("--connect", endpoint)]
    server = Process(
        [binaries["server"], "--zenoh-config", CLUSTER / "server.json5", *connect,
         "--http", f"127.0.0.1:{free_port()}", "--data-dir", tmp_path / "data"],
        "HTTP admin API ready",
    )
    try:
        with zmpc.Client(endpoints, timeout=0.5) as client:
            client.configure("mesh-1", {})
            before = client.step("mesh-1", state=[0.0, 0.0, 0.02, 0.0], reference=0.0)
            assert before.server and all(c in "0123456789abcdef" for c in before.server)
            # Kill the router the client is attached to (its zenoh id is in the router's
            # ready line).
            attached = [str(zid) for zid in client._session.info.routers_zid()]
            used = next(i for i, router in enumerate(routers) if any(zid in router.ready_line for zid in attached))
            routers[used].kill()
            # The client and the server both move to router B; until then steps time out.
            deadline = time.monotonic() + 15.0
            answered = None
            while answered is None and time.monotonic() < deadline:
                try:
                    answered = client.step("mesh-1", state=[0.0, 0.0, 0.02, 0.0], reference=0.0)
                except zmpc.ZmpcTimeout:
                    time.sleep(0.1)
            assert answered is not None, "no step answered through router B within 15 s"
            for i in range(1, 21):
                command = client.step("mesh-1", state=[0.0, 0.0, 0.02, 0.0], reference=0.0)
                assert command.seq == answered.seq + i
                assert command.server == before.server
    finally:
        server.stop()
        for router in routers:
            router.stop()
