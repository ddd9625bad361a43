"""The dataset mixture `config.data.datasets` names: entries (name, weight, feature map) and their sources.

Apart from the readers because the config check (training/loop.py) validates the mixture without
opening a dataset, and every other data module starts from the same resolved entries.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Entry:
    """One `config.data.datasets` entry: name, normalised weight, and its feature map."""

    name: str
    weight: float
    layout: str
    features: object


def dataset_entries(config) -> list[Entry]:
    """The mixture: `data.datasets` entries (name, weight) or (name, weight, layout name in data.layouts)."""
    d = config.data
    entries = list(d.datasets)
    if not entries:
        raise ValueError("config.data.datasets is empty")
    out, seen = [], set()
    for e in entries:
        if not 2 <= len(e) <= 3:
            raise ValueError(f"config.data.datasets: entry {tuple(e)!r} must be (name, weight) or (name, weight, "
                             "layout)")
        name, layout = str(e[0]), str(e[2]) if len(e) == 3 else ""
        if name in seen:
            raise ValueError(f"config.data.datasets names {name!r} twice")
        seen.add(name)
        if layout and layout not in d.layouts:
            raise ValueError(f"config.data.datasets: dataset {name!r} asks for layout {layout!r}; config.data.layouts "
                             f"has {sorted(d.layouts.keys())}")
        out.append(Entry(name, float(e[1]), layout, d.layouts[layout] if layout else d.features))
    weights = np.asarray([e.weight for e in out])
    if (weights < 0).any() or weights.sum() <= 0:
        raise ValueError(f"config.data.datasets weights must be >= 0 with a positive sum, got {weights.tolist()}")
    return [dataclasses.replace(e, weight=float(w)) for e, w in zip(out, weights / weights.sum())]


def make_sources(config):
    """One rlds.RLDSSource per entry, in the mixture's order (opens each dataset's directory)."""
    from geovla_jax.data import rlds

    return [rlds.RLDSSource(e.name, config, i, e.features) for i, e in enumerate(dataset_entries(config))]
