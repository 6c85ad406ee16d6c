"""Python client of the zmpc service: model predictive control over Eclipse Zenoh.

>>> from zmpc import Client
>>> with Client("tcp/127.0.0.1:7447") as client:           # doctest: +SKIP
...     info = client.configure("cart-1", {"constraints": {"du": [-10, 10]}})
...     command = client.step("cart-1", state=[0, 0, 0.02, 0], reference=1.0)
...     print(command.u)

Errors: :class:`ZmpcError` carries the server's ``code`` and ``message``;
:class:`ZmpcTimeout` means no reply came in time, which is where a caller falls back
(for example to :class:`FallbackLaw`).

A plant of one's own: :func:`model_from_sympy` and :func:`model_from_casadi` write SymPy
expressions or a CasADi Function as the ``model`` of a session config
(``pip install zmpc[models]``).
"""

from ._client import Client, Stream
from ._errors import ZmpcError, ZmpcTimeout
from ._fallback import FallbackLaw
from ._models import model_from_casadi, model_from_sympy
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
    "model_from_casadi",
    "model_from_sympy",
]
