"""The service's replies as small dataclasses; each keeps the raw dict as well."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Union

Numbers = Union[float, List[float], List[List[float]]]
"""A number for a single input or output, a list for several, lists of lists for plans
and previews of several."""


def numbers(value: Any) -> Numbers:
    """A wire number, or a list (of lists) of them, as floats of the same shape."""
    if isinstance(value, list):
        if value and isinstance(value[0], list):
            return [numbers(item) for item in value]
        return [float(item) for item in value]
    return float(value)


@dataclass(frozen=True)
class Command:
    """The controller's answer to one Measurement.

    ``u`` is the force (N) to apply over the next period; ``u_plan`` the planned forces
    u(k..k+nc-1), whose next element is the first fallback when a command is lost.
    With several inputs ``u`` and ``du`` are lists of m and ``u_plan`` nc lists of m.
    ``status`` is ``"unconstrained"``, ``"optimal"``, ``"iteration_limit"`` or
    ``"infeasible"``; whatever it is, ``u`` and ``u_plan`` are within the hard input bounds.
    ``state_estimate`` is the x-hat(k) a session with an estimator used, ``slack`` the
    largest soft-bound violation the plan accepts (each ``None`` otherwise). For a
    nonlinear session ``u_plan`` is the whole planned force sequence (N values) and
    ``kkt`` the SQP's stationarity residual (``None`` for a linear one). ``server`` is
    the zenoh id of the server that computed it.
    """

    seq: int
    u: Numbers
    du: Numbers
    u_plan: List[Any]
    cost: float
    status: str
    iterations: int
    active: List[int]
    violation: float
    solve_ns: int
    raw: Dict[str, Any] = field(repr=False, compare=False)
    state_estimate: Optional[List[float]] = None
    slack: Optional[float] = None
    kkt: Optional[float] = None
    server: Optional[str] = None

    @classmethod
    def from_dict(cls, raw: Dict[str, Any]) -> "Command":
        # One Command per step: its fields are set at once, where the frozen dataclass's
        # __init__ sets them one by one through object.__setattr__ (half the time).
        command = object.__new__(cls)
        command.__dict__.update(
            seq=int(raw["seq"]),
            u=numbers(raw["u"]),
            du=numbers(raw["du"]),
            u_plan=numbers(raw["u_plan"]),
            cost=float(raw["cost"]),
            status=str(raw["status"]),
            iterations=int(raw["iterations"]),
            active=[int(row) for row in raw["active"]],
            violation=float(raw["violation"]),
            solve_ns=int(raw["solve_ns"]),
            raw=raw,
            state_estimate=[float(x) for x in raw["state_estimate"]] if "state_estimate" in raw else None,
            slack=float(raw["slack"]) if "slack" in raw else None,
            kkt=float(raw["kkt"]) if "kkt" in raw else None,
            server=str(raw["server"]) if "server" in raw else None,
        )
        return command


@dataclass(frozen=True)
class Gains:
    """The unconstrained law: du(k) = ky*r(k) - kmpc . [dx(k); y(k)].

    For one input and one output ``ky`` is a number and ``kmpc`` a list of n + 1; else
    ``ky`` is m lists of p and ``kmpc`` m lists of n + p."""

    ky: Numbers
    kmpc: List[Any]


@dataclass(frozen=True)
class SessionInfo:
    """What the server returns for a configured session."""

    id: str
    config: Dict[str, Any]
    gains: Gains
    spectral_radius: Optional[float]
    warnings: List[str]
    raw: Dict[str, Any] = field(repr=False, compare=False)

    @classmethod
    def from_dict(cls, raw: Dict[str, Any]) -> "SessionInfo":
        gains = raw["gains"]
        return cls(
            id=str(raw["id"]),
            config=raw["config"],
            gains=Gains(ky=numbers(gains["ky"]), kmpc=numbers(gains["kmpc"])),
            spectral_radius=raw.get("spectral_radius"),
            warnings=list(raw.get("warnings", [])),
            raw=raw,
        )
