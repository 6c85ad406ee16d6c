"""The edge agent as a ROS 2 node (``zmpc-agent run --plant ros2``), against a ROS 2
robot played by agent/bridges/ros2_cart.py, on a plain zenoh router (zmpc-router) as a
robot's ``rmw_zenohd``, with the real server behind it. Every message is checked with
an implementation independent of zmpc's: rosbags as the CDR codec and type hasher,
the xxhash package for GIDs, and the formats of ros2/rmw_zenoh's design."""

import json
import math
import re
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import xxhash
import zenoh
from rosbags.typesys import Stores, get_typestore

from conftest import ROOT, Process, Server, free_port
from test_recording import read_mcap
from zmpc import Client

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
CART = ROOT / "agent" / "bridges" / "ros2_cart.py"


def key(topic, type_name):
    package, _, name = type_name.rpartition("/")
    return f"0/{topic.strip('/')}/{package.replace('/', '::')}::dds_::{name}_/{TYPESTORE.hash_rihs01(type_name)}"


def session_on(endpoint):
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


class Robot:
    """A zenoh router, a zmpc server on it, and the ROS 2 cart simulator."""

    def __init__(self, binaries, tmp_path, cart_args=()):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = Process([binaries["router"], "--listen", self.endpoint], "router ready")
        self.server = Server(binaries["server"], tmp_path / "robot-data", ["--connect", self.endpoint])
        self.log = tmp_path / "cart.json"
        self.cart = Process(
            [sys.executable, CART, "--connect", self.endpoint, "--log", self.log, *cart_args], "ros2 cart ready"
        )

    def run_agent(self, binaries, args, timeout=60):
        return subprocess.run(
            [str(binaries["agent"]), "run", "--plant", "ros2", "--connect", self.endpoint, *map(str, args)],
            check=True, capture_output=True, text=True, timeout=timeout,
        )

    def cart_log(self):
        self.cart.stop()
        return json.loads(self.log.read_text())

    def stop(self):
        for process in (self.cart, self.server, self.router):
            process.stop()


def first(value):
    """The first input of a wire value: a number for one input, else a list."""
    return value if isinstance(value, (int, float)) else value[0]


def write_scenario(path, scenario):
    path.write_text(json.dumps(scenario))
    return path


def dropped_counts(stdout):
    line = next(line for line in stdout.splitlines() if line.startswith("ros2 joint states"))
    taken, stale = re.search(r"(\d+) taken, (\d+) samples without", line).groups()
    dropped = {kind: int(count) for kind, count in re.findall(r" ([a-z_]+) (\d+)", line.split("dropped:")[1])}
    return int(taken), int(stale), dropped


def agent_tokens(session, timeout=10):
    """The liveliness tokens of the agent's node, once it declared them."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        tokens = [str(reply.ok.key_expr) for reply in session.liveliness().get("@ros2_lv/0/**", timeout=2) if reply.ok]
        mine = [token for token in tokens if "/zmpc_agent_" in token]
        if len(mine) >= 3:
            return mine
        time.sleep(0.1)
    raise AssertionError(f"the agent's tokens did not appear: {tokens}")


def test_the_agent_holds_the_pendulum_tracks_a_step_and_rides_out_a_lost_stream(binaries, server, tmp_path):
    scenario = write_scenario(
        tmp_path / "step.json", {"session": {"ts": 0.1}, "steps": 100, "reference": [[0, 0], [2, 0.5]]}
    )
    robot = Robot(binaries, tmp_path, ["--x0", "0,0,0.05,0", "--duration", "10.5", "--blackout", "5:0.5"])
    observer = session_on(robot.endpoint)
    raw_commands = []
    subscriber = observer.declare_subscriber(
        key("/effort_controller/commands", FLOAT64_MULTI_ARRAY),
        lambda sample: raw_commands.append((sample.payload.to_bytes(), sample.attachment.to_bytes())),
    )
    record = tmp_path / "agent.mcap"
    try:
        found = {}
        watcher = threading.Thread(target=lambda: found.setdefault("tokens", agent_tokens(observer)), daemon=True)
        watcher.start()
        result = robot.run_agent(binaries, ["--session", "ros-cart", "--scenario", scenario, "--record", record])
        watcher.join(timeout=15)
        log = robot.cart_log()
    finally:
        subscriber.undeclare()
        robot.stop()
    samples = [sample for sample in log["samples"] if sample["t"] <= 10.0]

    # Closed loop: up all along, at the 0.5 m set-point by the end, through the blackout.
    assert max(abs(sample["state"][2]) for sample in samples) < 0.15
    assert abs(samples[-1]["state"][0] - 0.5) < 0.01
    assert all(math.isfinite(force) and abs(force) < 40 for force in (s["force"] for s in samples))
    blackout = [s for s in samples if not s["published"]]
    assert 45 <= len(blackout) <= 55

    # The agent counts the lost samples and falls back: the plan, then the gain law.
    taken, stale, dropped = dropped_counts(result.stdout)
    assert 4 <= stale <= 6, result.stdout
    assert taken > 800 and sum(dropped.values()) == 0, result.stdout
    assert "fallback: no fresh reading" in result.stderr
    fallbacks = re.search(r"fallbacks\s+plan buffer (\d+), gain law (\d+)", result.stdout)
    assert fallbacks and int(fallbacks.group(1)) >= 1 and int(fallbacks.group(2)) >= 1, result.stdout

    # Its publications: CDR with the little-endian header, decoded by rosbags; an empty
    # layout; attachments numbered from 1, stamped now, with the GID of its MP token.
    tokens = found["tokens"]
    publisher = next(token for token in tokens if "/MP/" in token)
    gid_value = xxhash.xxh3_128_intdigest(publisher.encode())
    gid = struct.pack("<QQ", gid_value & (2**64 - 1), gid_value >> 64)
    assert len(raw_commands) >= 100
    for index, (payload, attachment) in enumerate(raw_commands):
        assert payload[:4] == b"\x00\x01\x00\x00"
        message = TYPESTORE.deserialize_cdr(payload, FLOAT64_MULTI_ARRAY)
        assert len(message.layout.dim) == 0 and message.layout.data_offset == 0
        assert len(message.data) == 1 and math.isfinite(message.data[0])
        assert len(attachment) == 33
        sequence_number, stamp = struct.unpack_from("<qq", attachment)
        assert sequence_number == index + 1
        assert abs(stamp - time.time_ns()) < 120e9
        assert attachment[16] == 16 and attachment[17:] == gid
    assert [c["sequence_number"] for c in log["commands"]] == list(range(1, len(log["commands"]) + 1))

    # Its tokens: a node, a subscription and a publisher, as rmw_zenoh writes them.
    zid = r"[0-9a-f]+"
    qos = re.escape("::,10:,:,:,,")
    js_hash = TYPESTORE.hash_rihs01(JOINT_STATE)
    cmd_hash = TYPESTORE.hash_rihs01(FLOAT64_MULTI_ARRAY)
    patterns = [
        rf"@ros2_lv/0/{zid}/0/0/NN/%/%/zmpc_agent_ros_cart",
        rf"@ros2_lv/0/{zid}/0/1/MS/%/%/zmpc_agent_ros_cart/%joint_states/sensor_msgs::msg::dds_::JointState_/{js_hash}/{qos}",
        rf"@ros2_lv/0/{zid}/0/2/MP/%/%/zmpc_agent_ros_cart/%effort_controller%commands/"
        rf"std_msgs::msg::dds_::Float64MultiArray_/{cmd_hash}/{qos}",
    ]
    assert sorted(tokens) == sorted(tokens[:3]) and len(tokens) == 3, tokens
    for pattern in patterns:
        assert any(re.fullmatch(pattern, token) for token in tokens), (pattern, tokens)

    # The Measurements hold the cart's published states exactly, and the server's
    # Commands for them are what the same session stepped by JSON gives.
    messages = read_mcap(record)
    measurements = [doc for topic, _, doc in messages if topic == "/zmpc/measurement"]
    commands = {doc["seq"]: doc for topic, _, doc in messages if topic == "/zmpc/command"}
    published = {tuple(sample["state"]) for sample in log["samples"] if sample["published"]}
    assert len(measurements) >= 90
    assert all(tuple(m["state"]) in published for m in measurements)
    config = next(doc for topic, _, doc in messages if topic == "/zmpc/config")["config"]
    client = Client(server.endpoint, timeout=5.0)
    try:
        client.configure("json-cart", config)
        compared = 0
        for measurement in measurements:
            command = commands.get(measurement["seq"])
            replayed = client.step(
                "json-cart", state=measurement["state"], reference=measurement["reference"],
                seq=measurement["seq"], u_applied=measurement.get("u_applied"), t=measurement.get("t"),
            )
            if command is not None:
                assert abs(first(replayed.u) - command["u"]) <= 1e-9, (measurement["seq"], replayed.u, command["u"])
                compared += 1
    finally:
        client.close()
    assert compared >= 90
    # Each Command's force reached the cart as it was sent.
    received = [c["data"][0] for c in log["commands"]]
    assert all(any(abs(force - c["u"]) <= 1e-12 for force in received) for c in commands.values())


def attachment(sequence_number):
    return struct.pack("<qqB", sequence_number, time.time_ns(), 16) + bytes(16)


def joint_state(names, position, velocity):
    now = time.time_ns()
    stamp = TYPESTORE.types["builtin_interfaces/msg/Time"](sec=now // 10**9, nanosec=now % 10**9)
    message = TYPESTORE.types[JOINT_STATE](
        header=TYPESTORE.types["std_msgs/msg/Header"](stamp=stamp, frame_id=""),
        name=names, position=np.array(position, dtype=np.float64), velocity=np.array(velocity, dtype=np.float64),
        effort=np.array([], dtype=np.float64),
    )
    return bytes(TYPESTORE.serialize_cdr(message, JOINT_STATE))


def test_bad_joint_states_are_dropped_and_counted_and_a_set_point_topic_steers_an_estimating_session(
    binaries, tmp_path
):
    # The edge reads positions only: the session estimates the velocities.
    scenario = write_scenario(
        tmp_path / "estimating.json",
        {"session": {"ts": 0.1}, "steps": 60, "reference": [[0, 0]], "measurement": {"measured": [0, 2]}},
    )
    robot = Robot(binaries, tmp_path, ["--x0", "0,0,0.03,0", "--duration", "6.5"])
    intruder = session_on(robot.endpoint)
    names = ["slider_to_cart", "pendulum_joint"]
    states = key("/joint_states", JOINT_STATE)
    bad = {
        "no_attachment": (states, joint_state(names, [0.0, 0.0], [0.0, 0.0]), None),
        "wrong_type_hash": (states.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64,
                            joint_state(names, [0.0, 0.0], [0.0, 0.0]), attachment(1)),
        "undecodable": (states, b"\x00\x01\x00\x00\x01", attachment(1)),
        "missing_joint": (states, joint_state(names[:1], [0.0], [0.0]), attachment(1)),
        "mismatched_lengths": (states, joint_state(names, [0.0], [0.0, 0.0]), attachment(1)),
        "non_finite": (states, joint_state(names, [0.0, float("nan")], [0.0, 0.0]), attachment(1)),
    }
    set_point = TYPESTORE.types[FLOAT64_MULTI_ARRAY](
        layout=TYPESTORE.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
        data=np.array([0.3], dtype=np.float64),
    )
    set_point_payload = bytes(TYPESTORE.serialize_cdr(set_point, FLOAT64_MULTI_ARRAY))

    def intrude():
        agent_tokens(intruder)
        time.sleep(1.0)
        for round_number in range(3):
            for key_expr, payload, attached in bad.values():
                if attached is None:
                    intruder.put(key_expr, payload)
                else:
                    intruder.put(key_expr, payload, attachment=attached)
                time.sleep(0.05)
            intruder.put(key("/cart_setpoint", FLOAT64_MULTI_ARRAY), set_point_payload,
                         attachment=attachment(round_number + 1))
            time.sleep(0.3)

    record = tmp_path / "agent.mcap"
    try:
        thread = threading.Thread(target=intrude, daemon=True)
        thread.start()
        result = robot.run_agent(binaries, [
            "--session", "ros-estimating", "--scenario", scenario, "--reference-topic", "/cart_setpoint",
            "--record", record,
        ])
        thread.join(timeout=15)
        log = robot.cart_log()
    finally:
        intruder.close()
        robot.stop()

    taken, _, dropped = dropped_counts(result.stdout)
    assert dropped == {kind: 3 for kind in bad}, result.stdout
    assert taken > 400, result.stdout
    # Each kind is logged once, with its name.
    for kind in bad:
        assert result.stderr.count(f"kind=\"{kind}\"") + result.stderr.count(f"kind={kind}") == 1, result.stderr
    # The loop went on: up all along, and at the set-point published on the topic.
    samples = log["samples"]
    assert max(abs(sample["state"][2]) for sample in samples) < 0.15
    assert abs(samples[-1]["state"][0] - 0.3) < 0.02, samples[-1]
    # The session saw the positions alone.
    measurements = [doc for topic, _, doc in read_mcap(record) if topic == "/zmpc/measurement"]
    assert measurements and all(len(m["measured"]) == 2 and not m.get("state") for m in measurements)
