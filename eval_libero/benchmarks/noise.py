"""BID's temporally correlated action noise, a perturbation kind every benchmark shares (``--noise σ``).

Bidirectional Decoding's ``NoiseGenerator`` (``YuejiangLIU/bid_diffusion``), reimplemented. BID's runner draws once
per policy query on the predicted chunk (``disruptor.step(action_pred)``) and adds the draw's first entries to the
actions it executes. The harness does the same through the executor (:class:`ExecutionNoise`): the executor sees the
policy's clean chunks (its similarities, merges and BID's selection are unchanged); at every step that merged a
fresh chunk a new draw is made on that chunk (its whole predicted future from the action executed now, so the
draw's scale is the chunk's own step-to-step motion even when the rule keeps one action), and the action executed
``k`` steps after that query gets the draw's entry ``k`` (the draw's last entry once past its end). So closed loop
(a query every step) executes ``a + noise[0]`` every step, as BID's closed loop with ``n_action = 1``; open loop
with h = 8 executes ``a[k] + noise[k]``, k < 8, as BID's ``noise_cum``; EMA and AC, which query every step, draw
every step.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ChunkNoise", "ExecutionNoise"]


class ChunkNoise:
    """BID's temporally correlated action noise (``NoiseGenerator``), one draw per predicted chunk.

    For a predicted chunk ``a`` (H, D): draw per action dimension a magnitude m ~ U[0.5, 1.5) and a sign
    s ∈ {−1, +1} (both constant along the chunk); the raw step noise is ``σ · s · m · (a[t+1] − a[t])`` for
    t < H − 1 (the chunk's own step-to-step differences, so the noise is in the action's units and vanishes where
    the policy stands still); it is mixed with the previous chunk's step noise, ``ρ · previous + (1 − ρ) · raw``
    (the first chunk after :meth:`reset` uses the raw draw), and accumulated along the chunk:
    ``noise[t] = Σ_{j ≤ t} step[j]``. Entries 0 … H−2 are exactly BID's ``noise_cum`` (BID adds its first
    n_action entries to the executed actions); the extra last entry ``noise[H−1]`` repeats the last step once
    more, so the output has the chunk's shape. A previous step noise of another length is cut or padded with its
    last row before mixing. σ = 0 (or H < 2) gives zeros and draws nothing.

    Invariants: the output is linear in σ for a given draw; with ρ the lag-1 correlation of successive chunks'
    step noise (for identical chunks) is ρ.
    """

    def __init__(self, strength: float, correlation: float = 0.9) -> None:
        if strength < 0.0 or not 0.0 <= correlation <= 1.0:
            raise ValueError(f"need strength >= 0 and correlation in [0, 1], got {strength}, {correlation}")
        self.strength = float(strength)
        self.correlation = float(correlation)
        self._previous: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous chunk's draw (call at every episode start)."""
        self._previous = None

    def __call__(self, chunk: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noise for one predicted chunk.

        Args:
            chunk: (H, D) predicted absolute actions (px for Push-T).
            rng: the episode's generator (the only source of randomness).

        Returns:
            (H, D) float64 noise to add to the executed actions, same units as ``chunk``.
        """
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2:
            raise ValueError(f"chunk must be (H, D), got shape {chunk.shape}")
        horizon, dim = chunk.shape
        if self.strength == 0.0 or horizon < 2:
            return np.zeros_like(chunk)
        magnitude = rng.random(dim) + 0.5
        sign = rng.choice(np.array([-1.0, 1.0]), size=dim)
        step = self.strength * sign * magnitude * np.diff(chunk, axis=0)
        if self._previous is not None:
            previous = self._previous[: horizon - 1]
            if len(previous) < horizon - 1:
                pad = np.repeat(previous[-1:], horizon - 1 - len(previous), axis=0)
                previous = np.concatenate([previous, pad], axis=0)
            step = self.correlation * previous + (1.0 - self.correlation) * step
        self._previous = step
        noise = np.empty_like(chunk)
        noise[:-1] = np.cumsum(step, axis=0)
        noise[-1] = noise[-2] + step[-1]
        return noise


class ExecutionNoise:
    """:class:`ChunkNoise` applied to one episode's executed actions (see the module docstring).

    Args:
        strength: σ (0: no noise, nothing is drawn).
        correlation: ρ in [0, 1].
        seed: the episode's seed; the draws come from ``numpy.random.default_rng([seed, 0x401CE])``, private to
            the noise (the policy's and the benchmark's draws are unchanged by it).
    """

    def __init__(self, strength: float, correlation: float, seed: int) -> None:
        self.chunk_noise = ChunkNoise(strength, correlation)
        self._rng = np.random.default_rng([int(seed), 0x401CE])
        self._draw: np.ndarray | None = None
        self._index = 0

    def __call__(self, action: np.ndarray, fresh: bool, plan: np.ndarray | None) -> np.ndarray:
        """The executed action: ``action`` (D,) plus the current draw's next entry.

        Args:
            action: the executor's action for this step (env units).
            fresh: a new chunk was merged at this step (a fresh draw is made on ``plan``).
            plan: ``(T, D)``: the predicted chunk from the executed action on (``None`` or one action: no motion to
                scale by, so the draw is zero).
        """
        if self.chunk_noise.strength == 0.0:
            return action
        if fresh or self._draw is None:
            chunk = np.asarray(plan if plan is not None else action[None], dtype=np.float64)
            if chunk.shape[0] < 2:  # a one-action plan has no step to scale the noise by: hold the last draw's
                chunk = np.concatenate([chunk, chunk], axis=0)
            self._draw = self.chunk_noise(chunk, self._rng)
            self._index = 0
        entry = self._draw[min(self._index, len(self._draw) - 1)]
        self._index += 1
        return (np.asarray(action, dtype=np.float64) + entry).astype(np.asarray(action).dtype)
