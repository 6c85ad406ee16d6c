"""The local unconstrained law, computed from a session's gains, as the Rust agent does."""

from __future__ import annotations

import math
from typing import Optional, Sequence

from ._types import SessionInfo


class FallbackLaw:
    """u(k) = u(k-1) + ky*r(k) - kmpc . [x(k) - x(k-1); y(k)], clamped to the u bounds.

    It is the first move of the unconstrained MPC (eq. 17 of the paper), so it keeps a
    cart up while no command arrives. Build it once per session with
    :meth:`from_session_info`.
    """

    def __init__(self, ky: float, kmpc: Sequence[float], output_row: Sequence[float], u_bounds=None):
        self.ky = float(ky)
        self.kmpc = [float(k) for k in kmpc]
        self.output_row = [float(c) for c in output_row]
        self.u_bounds = tuple(u_bounds) if u_bounds is not None else None

    @classmethod
    def from_session_info(cls, info: SessionInfo) -> "FallbackLaw":
        plant = info.config.get("plant", {})
        if "state_space" in plant:
            output_row = plant["state_space"]["c"][0]
        else:
            output_row = [1.0, 0.0, 0.0, 0.0]
        u_bounds = info.config.get("constraints", {}).get("u")
        return cls(info.gains.ky, info.gains.kmpc, output_row, u_bounds)

    def control(
        self,
        state: Sequence[float],
        previous_state: Optional[Sequence[float]],
        previous_u: float,
        reference: float,
    ) -> float:
        """The force for state x(k), given x(k-1) (None: take dx = 0), u(k-1) and r(k)."""
        n = len(self.output_row)
        feedback = 0.0
        for i in range(n):
            delta = 0.0 if previous_state is None else state[i] - previous_state[i]
            feedback += self.kmpc[i] * delta
        output = sum(c * x for c, x in zip(self.output_row, state))
        feedback += self.kmpc[n] * output
        u = previous_u + self.ky * reference - feedback
        if self.u_bounds is not None:
            u = min(max(u, self.u_bounds[0]), self.u_bounds[1])
        return u if math.isfinite(u) else previous_u
