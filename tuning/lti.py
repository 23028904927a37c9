"""A continuous SISO plant with a dead time, the one model type that
identification (tuning.sysid) hands to design (tuning.pid).

    P(s) = num(s) / den(s) * exp(-s * delay_s)

Coefficients are highest power first (numpy.polyval / python-control order).
The frequency response is exact (the delay as exp(-j w delay)); only the
python-control transfer function, used for closed-loop poles and margins,
replaces the delay by a Pade approximation.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Plant:
    name: str
    num: tuple[float, ...]
    den: tuple[float, ...]
    delay_s: float = 0.0

    def __post_init__(self):
        if not self.den or self.den[0] == 0:
            raise ValueError(f"plant {self.name}: denominator needs a non-zero leading coefficient")
        if self.delay_s < 0 or not np.isfinite(self.delay_s):
            raise ValueError(f"plant {self.name}: delay_s must be finite and >= 0 (got {self.delay_s})")

    def freq(self, w_rps: np.ndarray) -> np.ndarray:
        """P(j w): (n_w,) complex for w_rps (n_w,) rad/s."""
        s = 1j * np.asarray(w_rps, np.float64)
        return np.polyval(self.num, s) / np.polyval(self.den, s) * np.exp(-s * self.delay_s)

    def tf(self, pade_order: int = 6):
        """python-control TransferFunction, the delay by a Pade approximation of pade_order."""
        import control
        g = control.tf(list(self.num), list(self.den))
        if self.delay_s > 0:
            g = g * control.tf(*control.pade(self.delay_s, pade_order))
        return g

    def with_delay(self, extra_s: float, name: str | None = None) -> "Plant":
        return dataclasses.replace(self, delay_s=self.delay_s + extra_s, name=name or self.name)

    def to_dict(self) -> dict:
        return {"name": self.name, "num": list(self.num), "den": list(self.den), "delay_s": self.delay_s}

    @classmethod
    def from_dict(cls, d: dict) -> "Plant":
        return cls(name=d["name"], num=tuple(d["num"]), den=tuple(d["den"]), delay_s=float(d["delay_s"]))
