"""The local unconstrained law, computed from a session's gains, as the Rust agent does."""

from __future__ import annotations

import math
from typing import Any, List, Optional, Sequence


def _rows(value: Any) -> List[List[float]]:
    """A number as [[x]], a flat list as one row, a list of lists as rows."""
    if isinstance(value, (int, float)):
        return [[float(value)]]
    if value and isinstance(value[0], (list, tuple)):
        return [[float(x) for x in row] for row in value]
    return [[float(x) for x in value]]


class FallbackLaw:
    """u(k) = u(k-1) + K_y*r(k) - K_mpc . [x(k) - x(k-1); y(k)], clamped to the u bounds.

    It is the first move of the unconstrained MPC (eq. 17 of the paper), so it keeps a
    cart up while no command arrives. Build it once per session with
    :meth:`from_session_info`. With one input and one output, forces, references and
    gains are numbers; with several, lists (one per input, one per output).
    """

    def __init__(self, ky: Any, kmpc: Sequence[Any], output_row: Sequence[Any], u_bounds=None):
        self.ky = _rows(ky)
        self.kmpc = _rows(kmpc)
        self.outputs = _rows(output_row)
        self._scalar = len(self.ky) == 1 and len(self.ky[0]) == 1
        if u_bounds is None:
            self.u_bounds = None
        elif isinstance(u_bounds[0], (list, tuple)):
            self.u_bounds = [tuple(pair) for pair in u_bounds]
        else:
            self.u_bounds = [tuple(u_bounds)] * len(self.ky)

    @classmethod
    def from_session_info(cls, info: Any) -> "FallbackLaw":
        plant = info.config.get("plant", {})
        if "state_space" in plant:
            outputs = plant["state_space"]["c"]
        else:
            indices = plant.get("cart_pendulum", {}).get("outputs", [0])
            outputs = [[1.0 if j == i else 0.0 for j in range(4)] for i in indices]
        u_bounds = info.config.get("constraints", {}).get("u")
        return cls(info.gains.ky, info.gains.kmpc, outputs, u_bounds)

    def control(
        self,
        state: Sequence[float],
        previous_state: Optional[Sequence[float]],
        previous_u: Any,
        reference: Any,
    ) -> Any:
        """The inputs for state x(k), given x(k-1) (None: take dx = 0), u(k-1) and r(k)."""
        n = len(self.outputs[0])
        x_aug = [0.0 if previous_state is None else state[i] - previous_state[i] for i in range(n)]
        x_aug += [sum(c * x for c, x in zip(row, state)) for row in self.outputs]
        held = [float(previous_u)] if isinstance(previous_u, (int, float)) else [float(u) for u in previous_u]
        r = [float(reference)] if isinstance(reference, (int, float)) else [float(v) for v in reference]
        forces = []
        for j, (ky, kmpc) in enumerate(zip(self.ky, self.kmpc)):
            u = held[j] + sum(k * v for k, v in zip(ky, r)) - sum(k * x for k, x in zip(kmpc, x_aug))
            if self.u_bounds is not None:
                u = min(max(u, self.u_bounds[j][0]), self.u_bounds[j][1])
            forces.append(u if math.isfinite(u) else held[j])
        return forces[0] if self._scalar else forces
