"""Execution strategies: how predicted action chunks [B, T, 7] become one action per control step.

`OpenLoop` executes the first k actions of each chunk, then queries again; `AdaptiveEnsemble` (CogACT)
queries every step and averages the predictions made for the current step by the last K chunks,
weighted by exp(alpha * cosine similarity) to the newest one. The evaluation (evaluation.py) and a
robot loop drive them; they never touch the model.

Two ways to drive one: `strategy(query)` gives the action of one control step (a robot loop);
`strategy.block(query)` gives every action to execute before the next query, [B, n, 7], which the
evaluation runs as one jitted scan over the simulator (one dispatch per chunk, not per step).
"""

from __future__ import annotations

import collections
from typing import Callable

import numpy as np

class OpenLoop:
    """Execute the first `k` actions of each chunk, then query again (all worlds of a batch together)."""

    def __init__(self, k: int = 8):
        if k < 1:
            raise ValueError(f"OpenLoop: k must be >= 1, got {k}")
        self.k = k
        self.reset()

    def reset(self):
        self._chunk, self._used = None, 0

    def needs_query(self) -> bool:
        """Whether the next call queries (a driver of several strategies batches those that do)."""
        return self._chunk is None or self._used >= min(self.k, self._chunk.shape[1])

    def __call__(self, query: Callable[[], np.ndarray]) -> np.ndarray:
        """query() -> chunks [B, T, 7] (called only when a new chunk is needed); returns [B, 7]."""
        if self.needs_query():
            self._chunk, self._used = np.asarray(query()), 0
        action = self._chunk[:, self._used]
        self._used += 1
        return action

    def block(self, query: Callable[[], np.ndarray]) -> np.ndarray:
        """A fresh chunk's first k actions [B, min(k, T), 7]: everything executed before the next query."""
        chunk = np.asarray(query())
        self._chunk, self._used = chunk, min(self.k, chunk.shape[1])
        return chunk[:, :self._used]


def ensemble_weights(candidates: np.ndarray, alpha: float) -> np.ndarray:
    """CogACT's adaptive weights [B, K] over candidate actions [B, K, A] whose last row is the newest.

    w_i ∝ exp(alpha * cos(a_i, a_newest)); a zero action has cosine 0 to everything.
    """
    ref = candidates[:, -1:, :]
    dot = np.sum(candidates * ref, axis=-1)
    norms = np.linalg.norm(candidates, axis=-1) * np.linalg.norm(ref, axis=-1)
    cos = np.where(norms > 0, dot / np.maximum(norms, 1e-12), 0.0)
    w = np.exp(alpha * cos)
    return w / w.sum(axis=1, keepdims=True)


class AdaptiveEnsemble:
    """Query every step; the executed action averages the predictions for *this* step made by the last
    `horizon` chunks (chunk from i steps ago contributes its element i), with `ensemble_weights`."""

    def __init__(self, horizon: int = 16, alpha: float = 0.1):
        if horizon < 1:
            raise ValueError(f"AdaptiveEnsemble: horizon must be >= 1, got {horizon}")
        self.horizon, self.alpha = horizon, alpha
        self.reset()

    def reset(self):
        self._history = collections.deque(maxlen=self.horizon)

    def needs_query(self) -> bool:
        return True

    def __call__(self, query: Callable[[], np.ndarray]) -> np.ndarray:
        chunk = np.asarray(query())
        if chunk.shape[1] < self.horizon:
            raise ValueError(f"AdaptiveEnsemble: horizon {self.horizon} exceeds the chunk length {chunk.shape[1]}")
        self._history.append(chunk)
        n = len(self._history)
        # Oldest first: the chunk predicted n-1 steps ago holds this step at index n-1, the newest at 0.
        candidates = np.stack([c[:, n - 1 - i] for i, c in enumerate(self._history)], axis=1)   # [B, n, A]
        w = ensemble_weights(candidates, self.alpha)
        return np.sum(w[..., None] * candidates, axis=1).astype(np.float32)

    def block(self, query: Callable[[], np.ndarray]) -> np.ndarray:
        """[B, 1, 7]: the ensemble queries every step."""
        return self(query)[:, None]


def action_block(strategy, query: Callable[[], np.ndarray]) -> np.ndarray:
    """The actions [B, n, 7] `strategy` executes before it queries again (one step for a strategy that
    only has `__call__`)."""
    if hasattr(strategy, "block"):
        return np.asarray(strategy.block(query))
    return np.asarray(strategy(query))[:, None]


def make_strategy(name: str, *, open_loop_steps: int = 8, horizon: int = 16, alpha: float = 0.1):
    """'open_loop' | 'ensemble' -> a fresh strategy object."""
    if name == "open_loop":
        return OpenLoop(open_loop_steps)
    if name == "ensemble":
        return AdaptiveEnsemble(horizon, alpha)
    raise ValueError(f"strategy must be 'open_loop' or 'ensemble', got {name!r}")

