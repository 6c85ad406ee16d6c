"""The service's replies as small dataclasses; each keeps the raw dict as well."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional


@dataclass(frozen=True)
class Command:
    """The controller's answer to one Measurement.

    ``u`` is the force (N) to apply over the next period; ``u_plan`` the planned forces
    u(k..k+nc-1), whose next element is the first fallback when a command is lost.
    ``status`` is ``"unconstrained"``, ``"optimal"`` or ``"iteration_limit"``.
    """

    seq: int
    u: float
    du: float
    u_plan: List[float]
    cost: float
    status: str
    iterations: int
    active: List[int]
    violation: float
    solve_ns: int
    raw: Dict[str, Any] = field(repr=False, compare=False)

    @classmethod
    def from_dict(cls, raw: Dict[str, Any]) -> "Command":
        return cls(
            seq=int(raw["seq"]),
            u=float(raw["u"]),
            du=float(raw["du"]),
            u_plan=[float(u) for u in raw["u_plan"]],
            cost=float(raw["cost"]),
            status=str(raw["status"]),
            iterations=int(raw["iterations"]),
            active=[int(row) for row in raw["active"]],
            violation=float(raw["violation"]),
            solve_ns=int(raw["solve_ns"]),
            raw=raw,
        )


@dataclass(frozen=True)
class Gains:
    """The unconstrained law: du(k) = ky*r(k) - kmpc . [dx(k); y(k)]."""

    ky: float
    kmpc: List[float]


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
            gains=Gains(ky=float(gains["ky"]), kmpc=[float(k) for k in gains["kmpc"]]),
            spectral_radius=raw.get("spectral_radius"),
            warnings=list(raw.get("warnings", [])),
            raw=raw,
        )
