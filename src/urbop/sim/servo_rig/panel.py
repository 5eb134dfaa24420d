"""Resistive touch-panel measurement model.

A reading is the contact point plus Gaussian noise (``noise_m`` per axis), quantised to the
ADC step across the panel (``resolution_m``), taken at ``rate_hz``. No contact, no reading
(``None``): off the panel, or while the ball is in the air -- the "air bubble" of the paper's
Fig. 17, given here as time windows (a bouncing ball's flight is not in the rolling model).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from urbop.sim.servo_rig.rigfile import RigSpec


class TouchPanel:
    def __init__(self, spec: RigSpec, rng: np.random.Generator,
                 dropouts: Sequence[tuple[float, float]] = ()) -> None:
        self.half = (spec.panel_size_m[0] / 2.0, spec.panel_size_m[1] / 2.0)
        self.res = spec.panel_resolution_m
        self.noise = spec.panel_noise_m
        self.period_s = 1.0 / spec.panel_rate_hz
        self.dropouts = tuple(dropouts)
        self.rng = rng

    def on_panel(self, x: float, y: float) -> bool:
        return abs(x) <= self.half[0] and abs(y) <= self.half[1]

    def in_contact(self, t_s: float, x: float, y: float) -> bool:
        if not self.on_panel(x, y):
            return False
        return not any(t0 <= t_s < t1 for t0, t1 in self.dropouts)

    def read(self, t_s: float, x: float, y: float) -> tuple[float, float] | None:
        """The panel's reading (m, panel centre origin) of a contact at ``(x, y)``, or None."""
        if not self.in_contact(t_s, x, y):
            return None
        nx, ny = self.rng.normal(0.0, self.noise, 2) if self.noise > 0 else (0.0, 0.0)
        # The ADC counts from the panel's corner; the reading is the centre of its count.
        qx = (math.floor((x + nx + self.half[0]) / self.res[0]) + 0.5) * self.res[0] - self.half[0]
        qy = (math.floor((y + ny + self.half[1]) / self.res[1]) + 0.5) * self.res[1] - self.half[1]
        return (qx, qy)
