"""A session's recording, read as its users read it: downloaded from the real server's
HTTP API after real Python zenoh steps, and written at the edge by ``zmpc-agent run
--record``, each opened with the ``mcap`` package and every message checked against its
channel's JSON schema with ``jsonschema``, as Foxglove reads them."""

import json
import subprocess
import urllib.request

import jsonschema
from mcap.reader import make_reader

from zmpc import Client

TOPICS = {"/zmpc/config", "/zmpc/measurement", "/zmpc/command", "/zmpc/plant"}


def read_mcap(path):
    """Every message of an MCAP file as (topic, log_time, decoded JSON), checking each
    against its channel's schema."""
    messages = []
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        assert reader.get_header().profile == "zmpc"
        for schema, channel, message in reader.iter_messages():
            assert channel.topic in TOPICS
            assert channel.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            document = json.loads(message.data)
            jsonschema.Draft202012Validator(json.loads(schema.data)).validate(document)
            messages.append((channel.topic, message.log_time, document))
    assert summary.statistics.message_count == len(messages)
    return messages


def test_the_servers_recording_opens_as_mcap_with_valid_schemas(server, tmp_path):
    commands = []
    with Client(server.endpoint, timeout=5.0) as client:
        client.configure("py-record", {"np": 20})
        state = [0.0, 0.0, 0.05, 0.0]
        for seq in range(1, 41):
            commands.append(client.step("py-record", state=state, reference=0.0, seq=seq))
    url = f"http://127.0.0.1:{server.http_port}/api/v1/sessions/py-record/recording?format=mcap"
    path = tmp_path / "server.mcap"
    with urllib.request.urlopen(url, timeout=10) as response:
        assert response.status == 200
        path.write_bytes(response.read())
    messages = read_mcap(path)
    by_topic = {topic: [doc for t, _, doc in messages if t == topic] for topic in TOPICS}
    assert [event["change"] for event in by_topic["/zmpc/config"]] == ["configure"]
    assert by_topic["/zmpc/config"][0]["config"]["np"] == 20
    assert [m["seq"] for m in by_topic["/zmpc/measurement"]] == list(range(1, 41))
    recorded = by_topic["/zmpc/command"]
    assert [c["seq"] for c in recorded] == list(range(1, 41))
    for document, command in zip(recorded, commands):
        assert document["u"] == command.u
        assert document["server"] == command.server
    # Log times: each Command after its Measurement, in order.
    times = {}
    for topic, log_time, document in messages:
        times.setdefault(topic, []).append(log_time)
    assert times["/zmpc/measurement"] == sorted(times["/zmpc/measurement"])
    assert all(c >= m for m, c in zip(times["/zmpc/measurement"], times["/zmpc/command"]))


def test_the_edge_recording_has_the_plants_true_state(server, binaries, tmp_path):
    path = tmp_path / "edge.mcap"
    subprocess.run(
        [str(binaries["agent"]), "run", "--connect", server.endpoint, "--session", "py-edge", "--record", str(path)],
        check=True, capture_output=True, timeout=60,
    )
    messages = read_mcap(path)
    plant = [doc for topic, _, doc in messages if topic == "/zmpc/plant"]
    commands = {doc["seq"]: doc for topic, _, doc in messages if topic == "/zmpc/command"}
    assert len(plant) == 150
    for sample in plant:
        assert len(sample["state"]) == 4
        # The force applied is the Command's, when it came from the controller.
        if not sample["source"].startswith("fallback"):
            assert sample["u"] == [commands[sample["seq"]]["u"]]
    # The replay of the edge's recording gives its forces again.
    replay = subprocess.run(
        [str(binaries["agent"]), "replay", str(path)], check=True, capture_output=True, text=True, timeout=60,
    )
    assert "differing          0 " in replay.stdout, replay.stdout
