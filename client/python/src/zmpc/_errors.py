"""The two ways a call can fail: the server refused it, or no reply came in time."""

from __future__ import annotations

import json
from typing import Optional


class ZmpcError(Exception):
    """The server answered with an error.

    Attributes:
        code: the server's error code, e.g. ``"bad_measurement"``, ``"unknown_session"``,
            ``"stale_measurement"``, ``"bad_config"``, ``"quota_exceeded"``,
            ``"rate_limited"`` (see docs/protocol.md).
        message: the server's explanation, e.g. "state must hold 4 finite numbers, got 3".
        seq: the seq of the refused Measurement, when the server could read it.
    """

    def __init__(self, code: str, message: str, seq: Optional[int] = None):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.seq = seq

    @classmethod
    def from_payload(cls, payload: bytes) -> "ZmpcError":
        """Decodes an Error reply ``{"seq": ..., "error": {"code": ..., "message": ...}}``."""
        try:
            value = json.loads(payload)
            error = value["error"]
            return cls(str(error["code"]), str(error["message"]), value.get("seq"))
        except (ValueError, KeyError, TypeError):
            return cls("bad_reply", f"undecodable error reply: {payload[:200]!r}")


class ZmpcTimeout(Exception):
    """No reply arrived within the timeout, or no server answers the key.

    This is where an edge agent falls back: apply the rest of the last ``u_plan``, then
    :class:`zmpc.FallbackLaw`.
    """
