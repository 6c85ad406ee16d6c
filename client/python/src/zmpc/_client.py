"""The zenoh client: configuration queries, step queries and the streaming path."""

from __future__ import annotations

import collections
import json
import math
import os
import queue
import threading
import time
import warnings
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple, Union

import orjson
import zenoh

from ._errors import ZmpcError, ZmpcTimeout
from ._types import Command, SessionInfo

# The error reply zenoh itself produces when a query times out. The server's own error
# replies are always JSON objects, so this cannot be mistaken for one.
_ZENOH_TIMEOUT = b"Timeout"

Reference = Union[float, Sequence[float], Sequence[Sequence[float]]]
"""A set-point r(k) held over the window, or the np future set-points r(k+1..k+np); with
several outputs, p set-points held, or np lists of p."""


def _floats(values: Iterable[float], name: str) -> List[float]:
    numbers = [float(value) for value in values]
    if not all(map(math.isfinite, numbers)):
        raise ValueError(f"{name} holds a number that is not finite: {numbers}")
    return numbers


def _numbers(value: Any, name: str) -> Any:
    """A number, or lists (of lists) of them, as finite floats of the same shape."""
    if isinstance(value, (int, float)):
        return _floats((value,), name)[0]
    return [_numbers(item, name) for item in value]


def _check(state: Optional[Sequence[float]], reference: Optional[Reference], measured: Optional[Sequence[float]]) -> None:
    if reference is None:
        raise TypeError("reference is required")
    if (state is None) == (measured is None):
        raise TypeError("give either state (the full state) or measured (for a session with an estimator)")


def _measurement(
    seq: int,
    state: Optional[Sequence[float]],
    reference: Optional[Reference],
    u_applied: Any,
    t: Optional[float],
    measured: Optional[Sequence[float]] = None,
) -> bytes:
    """The Measurement's JSON. Every number is checked finite here, since orjson, which
    encodes the hot path in a fraction of the json module's time, writes NaN as null."""
    message: Dict[str, Any] = {"seq": int(seq)}
    if state is not None:
        message["state"] = _floats(state, "state")
    else:
        message["measured"] = _floats(measured, "measured")
    message["reference"] = _numbers(reference, "reference")
    if u_applied is not None:
        message["u_applied"] = _numbers(u_applied, "u_applied")
    if t is not None:
        message["t"] = _floats((t,), "t")[0]
    return orjson.dumps(message)


def _decode_command(payload: bytes) -> Union[Command, ZmpcError]:
    """A Command, or the coded error a server published instead."""
    try:
        value = orjson.loads(payload)
        return ZmpcError.from_payload(payload) if "error" in value else Command.from_dict(value)
    except (ValueError, KeyError, TypeError):
        return ZmpcError("bad_reply", "undecodable command")


class Client:
    """A connection to a zmpc server over Zenoh, in client mode with multicast scouting off.

    Args:
        connect: the zenoh endpoint of the server (or a router), or several; by default
            ``tcp/127.0.0.1:7447``, or the endpoints of ``zenoh_config``.
        prefix: the service's key prefix.
        timeout: the default timeout of every call, in seconds.
        low_latency: zenoh's low-latency transport with QoS off, in effect when the
            server runs with ``--low-latency`` too (otherwise the link stays ordinary);
            see docs/benchmarks-analysis.md for when it pays.
        zenoh_config: a zenoh configuration to start from: a JSON5 file's path or a
            ``zenoh.Config``, for TLS (``transport/link/tls/*``) or credentials, as
            ``zmpc-agent --zenoh-config`` takes (deploy/agent-cart-1-mtls.json5).

    Use it as a context manager, or call :meth:`close`. Every call raises
    :class:`ZmpcError` when the server refuses it and :class:`ZmpcTimeout` when no reply
    arrives in time.
    """

    DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

    def __init__(
        self,
        connect: Union[None, str, Iterable[str]] = None,
        prefix: str = "zmpc",
        timeout: float = 1.0,
        low_latency: bool = False,
        zenoh_config: Union[None, str, "os.PathLike[str]", zenoh.Config] = None,
    ):
        if zenoh_config is None:
            config = zenoh.Config()
        elif isinstance(zenoh_config, zenoh.Config):
            config = zenoh_config
        else:
            config = zenoh.Config.from_file(os.fspath(zenoh_config))
        if connect is None and zenoh_config is None:
            connect = self.DEFAULT_ENDPOINT
        config.insert_json5("mode", '"client"')
        if connect is not None:
            endpoints: List[str] = [connect] if isinstance(connect, str) else list(connect)
            config.insert_json5("connect/endpoints", json.dumps(endpoints))
        config.insert_json5("scouting/multicast/enabled", "false")
        if low_latency:
            # The keys of zmpc_proto::transport::LOW_LATENCY.
            config.insert_json5("transport/unicast/lowlatency", "true")
            config.insert_json5("transport/unicast/qos/enabled", "false")
        self.prefix = prefix
        self.timeout = float(timeout)
        self._session = zenoh.open(config)
        self._last_seq: Dict[str, int] = {}
        # A declared querier per (step key, timeout), zenoh's way to send repeated gets
        # to one key; from Python it is within the noise of `session.get`
        # (docs/benchmarks-analysis.md, "The Python client").
        self._queriers: "collections.OrderedDict[Tuple[str, float], zenoh.Querier]" = collections.OrderedDict()
        self._queriers_lock = threading.Lock()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Closes the zenoh session."""
        with self._queriers_lock:
            for querier in self._queriers.values():
                querier.undeclare()
            self._queriers.clear()
        self._session.close()

    def _key(self, session_id: str, channel: str) -> str:
        return f"{self.prefix}/session/{session_id}/{channel}"

    # Steps of this many (session, timeout) pairs keep their querier; more, the least
    # recently used is undeclared.
    _QUERIERS = 64

    def _querier(self, key: str, seconds: float) -> "zenoh.Querier":
        with self._queriers_lock:
            querier = self._queriers.get((key, seconds))
            if querier is not None:
                self._queriers.move_to_end((key, seconds))
                return querier
            querier = self._session.declare_querier(
                key, timeout=seconds, consolidation=zenoh.ConsolidationMode.NONE
            )
            self._queriers[(key, seconds)] = querier
            if len(self._queriers) > self._QUERIERS:
                self._queriers.popitem(last=False)[1].undeclare()
            return querier

    def _query(self, key: str, payload: Optional[bytes], timeout: Optional[float], repeated: bool = False) -> Any:
        seconds = self.timeout if timeout is None else float(timeout)
        if repeated:
            replies = self._querier(key, seconds).get(payload=payload)
        else:
            replies = self._session.get(
                key, payload=payload, timeout=seconds, consolidation=zenoh.ConsolidationMode.NONE
            )
        for reply in replies:
            if reply.ok is not None:
                return orjson.loads(reply.ok.payload.to_bytes())
            payload = reply.err.payload.to_bytes()
            if payload == _ZENOH_TIMEOUT:
                break
            raise ZmpcError.from_payload(payload)
        raise ZmpcTimeout(f"no reply on {key} within {seconds} s")

    def configure(self, session_id: str, config: Dict[str, Any], timeout: Optional[float] = None) -> SessionInfo:
        """Creates or replaces a session. Every field of ``config`` is optional (the
        paper's defaults). Returns the SessionInfo: the full config, the gains, the
        closed-loop spectral radius and warnings."""
        payload = json.dumps(config, allow_nan=False).encode()
        info = SessionInfo.from_dict(self._query(self._key(session_id, "config"), payload, timeout))
        self._last_seq.pop(session_id, None)
        return info

    def tune(self, session_id: str, partial: Dict[str, Any], timeout: Optional[float] = None) -> SessionInfo:
        """Retunes a live session between two steps: ``partial`` gives any of
        ``weights``, ``rw``, ``constraints`` and ``solver``, which replace the session's.
        The controller keeps its memory (x(k-1), u(k-1), the seq), so seq numbering goes
        on. Returns the new SessionInfo, with the gains recomputed. A tune naming
        ``plant``, ``ts``, ``np`` or ``nc`` raises ZmpcError ``bad_config``."""
        payload = json.dumps(partial, allow_nan=False).encode()
        return SessionInfo.from_dict(self._query(self._key(session_id, "tune"), payload, timeout))

    def get_config(self, session_id: str, timeout: Optional[float] = None) -> Dict[str, Any]:
        """The current configuration of a session, with all defaults filled in."""
        return self._query(self._key(session_id, "config"), None, timeout)

    def _next_seq(self, session_id: str, seq: Optional[int]) -> int:
        if seq is None:
            seq = self._last_seq.get(session_id, 0) + 1
        self._last_seq[session_id] = int(seq)
        return int(seq)

    def step(
        self,
        session_id: str,
        state: Optional[Sequence[float]] = None,
        reference: Optional[Reference] = None,
        seq: Optional[int] = None,
        u_applied: Optional[Union[float, Sequence[float]]] = None,
        timeout: Optional[float] = None,
        t: Optional[float] = None,
        measured: Optional[Sequence[float]] = None,
    ) -> Command:
        """One solve step by query: sends the Measurement, returns the Command.

        ``seq`` is tracked per session when omitted (last seq + 1). ``u_applied`` is the
        force actually applied over the last period, when it differs from the last
        command (a fallback, a clipped force). A session with an estimator takes
        ``measured`` (its ``estimator.measured`` states, in order) instead of ``state``,
        and its Command carries ``state_estimate``.
        """
        _check(state, reference, measured)
        payload = _measurement(self._next_seq(session_id, seq), state, reference, u_applied, t, measured)
        return Command.from_dict(self._query(self._key(session_id, "step"), payload, timeout, repeated=True))

    def stream(self, session_id: str, callback: Optional[Callable[[Union[Command, ZmpcError]], None]] = None) -> "Stream":
        """The streaming path of a session: publish Measurements with :meth:`Stream.send`,
        receive Commands with :meth:`Stream.recv` or, if given, ``callback``.

        ``callback`` runs on a zenoh thread: it must not block or call zenoh.
        """
        return Stream(self, session_id, callback)


class Stream:
    """Measurements out on ``P/session/{id}/measurement``, Commands in on ``.../command``."""

    _QUEUE_LIMIT = 256
    # How long a new stream waits for a server to subscribe to its Measurements.
    _SUBSCRIBER_WAIT = 1.0

    def __init__(self, client: Client, session_id: str, callback: Optional[Callable[[Union[Command, ZmpcError]], None]]):
        self._client = client
        self._session_id = session_id
        self._callback = callback
        # The payloads of Commands not yet received, decoded by `recv`.
        self._replies: "queue.SimpleQueue[bytes]" = queue.SimpleQueue()
        session = client._session
        # Not express, as in the Rust client and for the server's Commands: zenoh batches
        # only under back-pressure, so a lone Measurement still leaves at once
        # (docs/benchmarks-analysis.md).
        self._publisher = session.declare_publisher(client._key(session_id, "measurement"))
        key = client._key(session_id, "command")
        if callback is None:
            # On zenoh's receive thread itself, not a Python thread it hands samples to:
            # one thread wake-up fewer per Command, as with zenoh's own channels. It
            # only queues the bytes.
            handler = zenoh.handlers.Callback(self._on_payload, indirect=False)
            self._subscriber = session.declare_subscriber(key, handler)
        else:
            self._subscriber = session.declare_subscriber(key, self._on_sample)
        self._await_subscriber()

    def _await_subscriber(self) -> None:
        """Waits (at most ``_SUBSCRIBER_WAIT``) until zenoh knows of a subscriber to the
        Measurements: a publisher sends nothing while it knows of none, and only the
        server that answers a session subscribes to it, so the first Measurements of a
        fresh stream would otherwise be dropped at the source. As the Rust client does."""
        matched = threading.Event()

        def on_status(status: "zenoh.MatchingStatus") -> None:
            if status.matching:
                matched.set()

        listener = self._publisher.declare_matching_listener(on_status)
        try:
            if not self._publisher.matching_status.matching and not matched.wait(self._SUBSCRIBER_WAIT):
                warnings.warn(
                    f"no server subscribes to session {self._session_id!r}'s Measurements yet "
                    "(is it configured?); streaming anyway",
                    RuntimeWarning,
                    stacklevel=3,
                )
        finally:
            listener.undeclare()

    def __enter__(self) -> "Stream":
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()

    def _on_payload(self, sample: "zenoh.Sample") -> None:
        replies = self._replies
        replies.put(sample.payload.to_bytes())
        if replies.qsize() > self._QUEUE_LIMIT:
            try:
                replies.get_nowait()  # the oldest
            except queue.Empty:
                pass

    def _on_sample(self, sample: "zenoh.Sample") -> None:
        # Runs on a thread zenoh starts: decode, hand over, return.
        self._callback(_decode_command(sample.payload.to_bytes()))

    def send(
        self,
        state: Optional[Sequence[float]] = None,
        reference: Optional[Reference] = None,
        seq: Optional[int] = None,
        u_applied: Optional[Union[float, Sequence[float]]] = None,
        t: Optional[float] = None,
        measured: Optional[Sequence[float]] = None,
    ) -> int:
        """Publishes a Measurement; returns its seq (tracked per session when omitted).
        As :meth:`Client.step`, ``measured`` replaces ``state`` for a session with an
        estimator."""
        _check(state, reference, measured)
        seq = self._client._next_seq(self._session_id, seq)
        self._publisher.put(_measurement(seq, state, reference, u_applied, t, measured))
        return seq

    def recv(self, timeout: Optional[float] = None) -> Command:
        """The Command answering the last Measurement sent, waiting at most ``timeout``
        seconds (default: the client's). Replies to older seqs are discarded, so a late
        command is never returned. Raises :class:`ZmpcError` for an error reply and
        :class:`ZmpcTimeout` when nothing arrives in time."""
        seconds = self._client.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + seconds
        expected = self._client._last_seq.get(self._session_id)
        while True:
            try:
                payload = self._replies.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise ZmpcTimeout(f"no command for session {self._session_id} within {seconds} s") from None
            reply = _decode_command(payload)
            if expected is not None and reply.seq is not None and reply.seq < expected:
                continue
            if isinstance(reply, ZmpcError):
                raise reply
            return reply

    def close(self) -> None:
        """Undeclares the publisher and the subscriber."""
        self._subscriber.undeclare()
        self._publisher.undeclare()
