"""Python client of the zmpc service: model predictive control over Eclipse Zenoh.

>>> from zmpc import Client
>>> with Client("tcp/127.0.0.1:7447") as client:           # doctest: +SKIP
...     info = client.configure("cart-1", {"constraints": {"du": [-10, 10]}})
...     command = client.step("cart-1", state=[0, 0, 0.02, 0], reference=1.0)
...     print(command.u)

Errors: :class:`ZmpcError` carries the server's ``code`` and ``message``;
:class:`ZmpcTimeout` means no reply came in time, which is where a caller falls back
(for example to :class:`FallbackLaw`).
"""

from ._client import Client, Stream
from ._errors import ZmpcError, ZmpcTimeout
from ._fallback import FallbackLaw
from ._types import Command, Gains, SessionInfo

__all__ = [
    "Client",
    "Command",
    "FallbackLaw",
    "Gains",
    "SessionInfo",
    "Stream",
    "ZmpcError",
    "ZmpcTimeout",
]
