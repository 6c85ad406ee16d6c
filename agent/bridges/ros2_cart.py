#!/usr/bin/env python3
"""A ROS 2 cart for `zmpc-agent run --plant ros2`, with no ROS install: it plays a
ros2_control robot on rmw_zenoh with eclipse-zenoh, and uses rosbags as its CDR codec.

Every 1/rate s it advances the paper's nonlinear cart (sim_cart.py's RK4 of equations
(5)-(6)) under the newest force it received, and publishes sensor_msgs/msg/JointState
(slider and pendulum joints, position and velocity, stamped now) with rmw_zenoh's
attachment and liveliness tokens. It applies the std_msgs/msg/Float64MultiArray
efforts it receives on the command topic; one without a valid attachment, with another
type hash, or with a non-finite first value is ignored and counted.

Its zenoh session is a peer connected to the router, as rmw_zenoh's nodes are by default.

Usage: ros2_cart.py --connect tcp/127.0.0.1:7447 [--domain 0] [--rate 100]
       [--x0 0,0,0.05,0] [--duration 10] [--blackout START:LENGTH] [--log FILE.json]

The cart is held at x0 (as by a hand on the pendulum) until the first command arrives;
the run's clock, --duration and --blackout count from then.
--blackout stops the JointStates for LENGTH s from START s (a cable pulled out);
--log writes, at exit, every published state and every received command.
"""
import argparse
import json
import math
import pathlib
import signal
import struct
import sys
import threading
import time

import numpy as np
import xxhash
import zenoh
from rosbags.typesys import Stores, get_typestore

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from sim_cart import advance  # noqa: E402

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
# rmw_zenoh's default QoS is reliable, volatile, keep-last 42; rclcpp's default depth is 10.
QOS = "::,10:,:,:,,"


def dds_type(name):
    package, _, message = name.rpartition("/")
    return f"{package.replace('/', '::')}::dds_::{message}_"


def topic_key(domain, topic, type_name):
    return f"{domain}/{topic.strip('/')}/{dds_type(type_name)}/{TYPESTORE.hash_rihs01(type_name)}"


def mangle(name):
    return name.replace("/", "%") or "%"


def endpoint_token(node, entity_id, kind, topic, type_name):
    """@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>/
    <topic>/<dds type>/<hash>/<qos>, with each / in a name as %."""
    return (f"{node['prefix']}/{entity_id}/{kind}/%/%/{node['name']}/{mangle(topic)}/"
            f"{mangle(dds_type(type_name))}/{TYPESTORE.hash_rihs01(type_name)}/{QOS}")


def gid(token):
    value = xxhash.xxh3_128_intdigest(token.encode())
    return struct.pack("<QQ", value & (2**64 - 1), value >> 64)


def attachment(sequence_number, gid_bytes):
    return struct.pack("<qqB", sequence_number, time.time_ns(), 16) + gid_bytes


def parse_attachment(raw):
    if raw is None or len(raw) != 33 or raw[16] != 16:
        return None
    sequence_number, source_timestamp = struct.unpack_from("<qq", raw)
    if sequence_number < 1:
        return None
    return {"sequence_number": sequence_number, "source_timestamp": source_timestamp, "gid": raw[17:].hex()}


def joint_state(names, state, stamp_ns):
    time_type = TYPESTORE.types["builtin_interfaces/msg/Time"]
    header = TYPESTORE.types["std_msgs/msg/Header"](
        stamp=time_type(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id="")
    message = TYPESTORE.types[JOINT_STATE](
        header=header, name=list(names),
        position=np.array([state[0], state[2]], dtype=np.float64),
        velocity=np.array([state[1], state[3]], dtype=np.float64),
        effort=np.array([], dtype=np.float64))
    return bytes(TYPESTORE.serialize_cdr(message, JOINT_STATE))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    parser.add_argument("--domain", type=int, default=0)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--substeps", type=int, default=4)
    parser.add_argument("--x0", default="0,0,0.05,0")
    parser.add_argument("--duration", type=float, default=3600.0)
    parser.add_argument("--joint-states", default="/joint_states")
    parser.add_argument("--joints", default="slider_to_cart,pendulum_joint")
    parser.add_argument("--command-topic", default="/effort_controller/commands")
    parser.add_argument("--blackout", default=None)
    parser.add_argument("--log", default=None)
    args = parser.parse_args()
    names = args.joints.split(",")
    blackout = [float(v) for v in args.blackout.split(":")] if args.blackout else None

    # rmw_zenoh's default session: a peer that connects to the router, multicast off,
    # listening on loopback only here.
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", json.dumps([args.connect]))
    config.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    zid = str(session.zid())
    node = {"prefix": f"@ros2_lv/{args.domain}/{zid}/0", "name": "ros2_cart_sim"}
    node_token = f"{node['prefix']}/0/NN/%/%/{node['name']}"
    publisher_token = endpoint_token(node, 1, "MP", args.joint_states, JOINT_STATE)
    subscription_token = endpoint_token(node, 2, "MS", args.command_topic, FLOAT64_MULTI_ARRAY)
    tokens = [session.liveliness().declare_token(t) for t in (node_token, publisher_token, subscription_token)]
    publisher_gid = gid(publisher_token)

    lock = threading.Lock()
    force = [0.0]
    commands = []
    ignored = {"no_attachment": 0, "wrong_type_hash": 0, "non_finite": 0}
    command_hash = TYPESTORE.hash_rihs01(FLOAT64_MULTI_ARRAY)

    def on_command(sample):
        key = str(sample.key_expr)
        if not key.endswith(command_hash):
            ignored["wrong_type_hash"] += 1
            return
        raw = sample.attachment.to_bytes() if sample.attachment is not None else None
        attached = parse_attachment(raw)
        if attached is None:
            ignored["no_attachment"] += 1
            return
        message = TYPESTORE.deserialize_cdr(sample.payload.to_bytes(), FLOAT64_MULTI_ARRAY)
        data = [float(v) for v in message.data]
        if not data or not all(math.isfinite(v) for v in data):
            ignored["non_finite"] += 1
            return
        with lock:
            force[0] = data[0]
            commands.append({"received_ns": time.time_ns(), "key": key, "data": data,
                             "dims": len(message.layout.dim), **attached})

    command_prefix = topic_key(args.domain, args.command_topic, FLOAT64_MULTI_ARRAY).rsplit("/", 1)[0]
    subscriber = session.declare_subscriber(f"{command_prefix}/*", on_command)
    state_publisher = session.declare_publisher(topic_key(args.domain, args.joint_states, JOINT_STATE))

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    state = [float(v) for v in args.x0.split(",")]
    period = 1.0 / args.rate
    samples = []
    sequence_number = 0
    print("ros2 cart ready", file=sys.stderr, flush=True)
    while not stop.is_set() and not commands:
        sequence_number += 1
        state_publisher.put(joint_state(names, state, time.time_ns()),
                            attachment=attachment(sequence_number, publisher_gid))
        stop.wait(period)
    started = time.monotonic()
    tick = 0
    while not stop.is_set():
        t = tick * period
        if t >= args.duration:
            break
        with lock:
            applied = force[0]
        silent = blackout is not None and blackout[0] <= t < blackout[0] + blackout[1]
        if not silent:
            sequence_number += 1
            state_publisher.put(joint_state(names, state, time.time_ns()),
                                attachment=attachment(sequence_number, publisher_gid))
        samples.append({"t": t, "state": state, "force": applied, "published": not silent})
        state = advance(state, applied, period, args.substeps)
        tick += 1
        delay = started + tick * period - time.monotonic()
        if delay > 0:
            stop.wait(delay)

    subscriber.undeclare()
    for token in tokens:
        token.undeclare()
    session.close()
    if args.log:
        with lock:
            log = {"zid": zid, "tokens": [node_token, publisher_token, subscription_token],
                   "samples": samples, "commands": commands, "ignored": ignored}
        pathlib.Path(args.log).write_text(json.dumps(log))


if __name__ == "__main__":
    main()
