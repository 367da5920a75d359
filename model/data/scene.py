"""An instance-labelled scan: the unit that loaders, generators, simulation and eval share."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Scene:
    """Points of one scan with ground-truth instance ids (0 = unannotated).

    `xyz` is float64 (N, 3) and finite; `rgb` is uint8 (N, 3) or None; `instances` is int64 (N,);
    `fields` holds other per-point scalars of length N (a laser scan's "intensity").
    """

    name: str
    xyz: np.ndarray
    rgb: np.ndarray | None
    instances: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.xyz)
        if self.instances.shape != (n,):
            raise ValueError(f"scene {self.name}: {len(self.instances)} labels for {n} points")
        if self.rgb is not None and self.rgb.shape != (n, 3):
            raise ValueError(
                f"scene {self.name}: rgb has shape {self.rgb.shape}, expected ({n}, 3)"
            )
        for key, values in self.fields.items():
            if len(values) != n:
                raise ValueError(f"scene {self.name}: field {key} has {len(values)} values for {n}")

    def __len__(self) -> int:
        return len(self.xyz)
