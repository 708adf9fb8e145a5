"""Sample blocks: what acquisition hands downstream (docs/design.md, "One way through").

A block is one channel's samples over a stretch of rig time: sample times on the rig clock
(float64 seconds), values in SI units, and a validity mask. A reading that is not real (a sensor
that did not answer, a malformed frame, a stuck value) is flagged ``valid=False`` with value NaN;
it is never filled in with an old or invented value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Block:
    channel: str
    t_s: np.ndarray  # float64, rig-clock seconds, strictly increasing
    value: np.ndarray  # float64, SI units; NaN where not valid
    valid: np.ndarray  # bool
    units: str

    def __post_init__(self) -> None:
        self.t_s = np.asarray(self.t_s, dtype=np.float64)
        self.value = np.asarray(self.value, dtype=np.float64)
        self.valid = np.asarray(self.valid, dtype=bool)
        if not (self.t_s.shape == self.value.shape == self.valid.shape) or self.t_s.ndim != 1:
            raise ValueError(
                f"block {self.channel!r}: t_s, value and valid must be 1-D and of "
                f"equal length (got {self.t_s.shape}, {self.value.shape}, "
                f"{self.valid.shape})"
            )

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def n_invalid(self) -> int:
        return int(self.valid.size - np.count_nonzero(self.valid))

    @classmethod
    def concat(cls, blocks: list["Block"]) -> "Block":
        """Join consecutive blocks of one channel."""
        if not blocks:
            raise ValueError("nothing to concatenate")
        first = blocks[0]
        if any(b.channel != first.channel or b.units != first.units for b in blocks):
            raise ValueError("blocks of different channels or units")
        return cls(
            first.channel,
            np.concatenate([b.t_s for b in blocks]),
            np.concatenate([b.value for b in blocks]),
            np.concatenate([b.valid for b in blocks]),
            first.units,
        )
