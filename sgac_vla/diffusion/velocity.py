"""Velocity self-guidance for LeRobot's flow-matching policies: π0, π0.5 and SmolVLA.

LeRobot samples a chunk by Euler integration from t = 1 (noise) to t = 0 (actions), ``x ← x + dt·v`` with
``dt = −1/N``, calling ``model.denoise_step(..., x_t=x, timestep=t)`` for the velocity. After
:func:`apply_velocity_guidance` every step uses

    v = v(x_t, s_t) + w·(v(x_t, s_t) − v(x_t, s_neg))          (:func:`sgac_vla.guidance.guide`)

where s_neg is the observation recorded Δt calls earlier (``negative="past"``, self-guidance), a noised
copy of s_t (``"noised"``), s_t at a noisier flow time (``"timestep"``) or a weaker policy on s_t
(``"weak"``).

How one call runs (``B`` rows):

* **batched** (default): the policy runs once on the 2B batch ``[s_t; s_neg]`` (one VLM prefix pass at 2B),
  the noise is drawn for B rows exactly as unguided sampling draws it and shared by both halves, and every
  ``denoise_step`` evaluates ``x_t`` of the first half for both halves in one 2B action-expert pass.
* **cached** (``mode="cached"``, SG only): the images and language of s_{t−Δt} were encoded into a prefix
  KV cache at the call Δt calls ago; that cache is kept and stacked under the current one, so the guided call
  costs one prefix pass at B plus 2B action-expert passes. Falls back to batched when no such cache exists
  (first call, after a reset, no model call happened exactly Δt calls ago, or the observation layout changed).

History contract: every observation passing through ``select_action`` or ``predict_action_chunk`` is recorded;
the first call after apply / ``handle.reset()`` / ``policy.reset()`` has no past and runs exactly unguided
(``handle.reset(rows=...)``: those rows only, see :mod:`sgac_vla.diffusion.base`),
and a guided call draws the same random numbers as the unguided one, so ``w = 0`` is bit-identical to the
plain policy.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, Unpack

import torch
from torch import Tensor

from sgac_vla.diffusion.base import (
    LeRobotGuidanceHandle,
    LeRobotGuidanceOptions,
    lerobot_class,
    read_options,
    supported_names,
)
from sgac_vla.diffusion.kv_cache import cache_rows, cache_signature, concat_caches, repeat_cache
from sgac_vla.diffusion.observation_batches import batch_size, repeat_rows, signature, stack_rows, tile_rows
from sgac_vla.guidance import (
    DEFAULT_W,
    ModelNegative,
    NegativeBranch,
    ObservationNegative,
    TimestepNegative,
    guide,
)
from sgac_vla.history import ObservationHistory
from sgac_vla.patching import PatchSet

__all__ = ["FlowFamily", "FLOW_FAMILIES", "flow_family", "VelocityGuidanceHandle", "apply_velocity_guidance"]

Mode = Literal["batched", "cached"]


@dataclass(frozen=True)
class FlowFamily:
    """Where guidance plugs into one LeRobot flow-matching policy class.

    Attributes:
        policy_class: the LeRobot class name.
        chunk_entry: the policy method that samples one chunk from a batch (``select_action`` and
            ``predict_action_chunk`` both reach it), called as ``fn(batch, *args, **kwargs)``.
        noise_arg: position of an explicit ``noise`` argument of ``chunk_entry`` after the batch, or ``None``
            when noise only travels as a keyword.
        state_arg: ``denoise_step`` takes the padded state (B, max_state_dim) as ``state=`` (π0 only).
    """

    policy_class: str
    chunk_entry: str
    noise_arg: int | None
    state_arg: bool


FLOW_FAMILIES: tuple[FlowFamily, ...] = (
    FlowFamily("PI05Policy", chunk_entry="predict_action_chunk", noise_arg=None, state_arg=False),
    FlowFamily("PI0Policy", chunk_entry="predict_action_chunk", noise_arg=None, state_arg=True),
    FlowFamily("SmolVLAPolicy", chunk_entry="_get_action_chunk", noise_arg=0, state_arg=False),
)
"""The LeRobot flow-matching policy classes velocity guidance supports, and where it plugs into each (π0.5 first:
``PI05Policy`` is matched by class name before ``PI0Policy``)."""


def flow_family(policy: Any) -> FlowFamily:
    """The :class:`FlowFamily` of ``policy``.

    Raises:
        TypeError: ``policy`` is not a LeRobot π0 / π0.5 / SmolVLA policy.
    """
    entry = lerobot_class(policy, "velocity")
    for family in FLOW_FAMILIES:
        if entry is not None and family.policy_class == entry.name:
            return family
    raise TypeError(f"velocity guidance supports LeRobot {supported_names('velocity')}, got {type(policy).__name__}")


@dataclass
class _PrefixContext:
    """The denoising context of B rows: what ``denoise_step`` receives besides ``x_t`` and ``timestep``.

    Attributes:
        pad_masks: ``prefix_pad_masks`` (B, P) bool.
        cache: the prefix KV cache (per layer (B, H_kv, P, d)).
        state: the padded state (B, max_state_dim) for π0, else ``None``.
    """

    pad_masks: Tensor
    cache: Any
    state: Tensor | None

    def stacked(self, other: _PrefixContext) -> _PrefixContext:
        """Rows of ``self`` then ``other`` (2B rows)."""
        state = None if self.state is None or other.state is None else torch.cat([self.state, other.state])
        return _PrefixContext(
            pad_masks=torch.cat([self.pad_masks, other.pad_masks.to(self.pad_masks.device)]),
            cache=concat_caches(self.cache, other.cache),
            state=state,
        )

    def compatible(self, other: _PrefixContext) -> bool:
        """Whether the two contexts can be stacked on the batch dimension."""
        same_state = (self.state is None) == (other.state is None) and (
            self.state is None or other.state is None or self.state.shape == other.state.shape
        )
        return (
            self.pad_masks.shape == other.pad_masks.shape
            and same_state
            and cache_signature(self.cache) == cache_signature(other.cache)
        )

    def as_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"prefix_pad_masks": self.pad_masks, "past_key_values": self.cache}
        if self.state is not None:
            kwargs["state"] = self.state
        return kwargs


def _context_from_kwargs(kwargs: Mapping[str, Any], rows: int | None = None) -> _PrefixContext:
    """The context ``denoise_step`` was called with, optionally its first ``rows`` rows copied."""
    masks, cache, state = kwargs["prefix_pad_masks"], kwargs["past_key_values"], kwargs.get("state")
    if rows is None:
        return _PrefixContext(masks, cache, state)
    return _PrefixContext(
        pad_masks=masks[:rows].clone(),
        cache=cache_rows(cache, rows),
        state=None if state is None else state[:rows].clone(),
    )


class _ContextCaptured(Exception):  # noqa: N818 - control flow, not an error
    """Raised to stop a weak policy's sampling once its denoising context is known."""

    def __init__(self, context: _PrefixContext) -> None:
        super().__init__("captured")
        self.context = context


def _require_x_t(args: tuple[Any, ...], kwargs: Mapping[str, Any]) -> Tensor:
    if args or "x_t" not in kwargs:
        raise TypeError(
            "denoise_step was called positionally; velocity guidance expects LeRobot's keyword call"
        )
    return kwargs["x_t"]


class VelocityGuidanceHandle(LeRobotGuidanceHandle):
    """Handle of velocity guidance on a π0 / π0.5 / SmolVLA policy (see module docstring).

    Attributes:
        family: which policy class and entry points are patched.
        negative: the negative branch.
        mode: ``"batched"`` or ``"cached"``.
        recorder: the observations recorded since the last reset.
        trace: one :class:`~sgac_vla.handle.GuidanceTrace` per sampled chunk (``path``: ``"unguided"``,
            ``"batched"``, ``"cached"`` or the negative's name).
    """

    method = "velocity"

    def __init__(
        self,
        policy: Any,
        patches: PatchSet,
        w: float,
        *,
        family: FlowFamily,
        negative: NegativeBranch,
        mode: Mode,
        history: ObservationHistory,
        schedule: str = "constant",
    ) -> None:
        super().__init__(policy, patches, w, negative=negative, history=history, schedule=schedule)
        self.family = family
        self.mode: Mode = mode
        self._prefixes: dict[int, tuple[_PrefixContext, dict[str, tuple[Any, ...]]]] = {}

    # ------------------------------------------------------------------ episode state
    def _reset(self) -> None:
        super()._reset()
        self._prefixes.clear()

    # ------------------------------------------------------------------ one chunk
    def sample_chunk(
        self, original: Callable[..., Tensor], batch: Mapping[str, Any], *args: Any, **kwargs: Any
    ) -> Tensor:
        """Sample one guided chunk through ``original`` (the policy's unpatched chunk entry)."""
        rows = batch_size(batch)
        call = self.recorder.calls
        path = self.open_call(rows).path
        if path == "unguided":
            return self._sample(original, batch, path, call, rows, args, kwargs)
        plain = self.unguided_rows(lambda: original(batch, *args, **kwargs))  # rows without a past (reset rows)
        return self.merge_rows(plain, self._sample(original, batch, path, call, rows, args, kwargs))

    def _sample(
        self,
        original: Callable[..., Tensor],
        batch: Mapping[str, Any],
        path: str,
        call: int,
        rows: int,
        args: tuple[Any, ...],
        kwargs: dict[str, Any],
    ) -> Tensor:
        kind = self.negative.kind
        inner = self.model.model
        call_patches = PatchSet(f"velocity guidance call {call}")
        try:
            with call_patches.installing():
                denoise = inner.denoise_step
                if path == "unguided":
                    if self.mode == "cached":
                        call_patches.setattr(inner, "denoise_step", self._capturing_step(denoise, call, rows))
                    return original(batch, *args, **kwargs)
                if path == "cached":
                    past = self._prefixes[call - self.recorder.delta_t][0]
                    call_patches.setattr(inner, "denoise_step", self._cached_step(denoise, call, rows, past))
                    return original(batch, *args, **kwargs)
                if kind == "observation":
                    big = stack_rows(batch, self._negative_batch(batch))
                    args, kwargs = self._tile_arguments(args, kwargs, rows)
                    call_patches.setattr(inner, "sample_noise", self._shared_noise(inner.sample_noise, rows))
                    call_patches.setattr(inner, "denoise_step", self._stacked_step(denoise, call, rows))
                    return original(big, *args, **kwargs)[:rows]
                if kind == "timestep":
                    call_patches.setattr(inner, "denoise_step", self._timestep_step(denoise))
                    return original(batch, *args, **kwargs)
                weak_context = self._weak_context(batch, args, kwargs, rows)
                call_patches.setattr(inner, "denoise_step", self._weak_step(denoise, weak_context))
                return original(batch, *args, **kwargs)
        finally:
            call_patches.restore()
            self._prune(call)

    def _negative_batch(self, batch: Mapping[str, Any]) -> Mapping[str, Any]:
        """The observation of the negative half (an observation-kind branch): s_{t−Δt} for SG."""
        branch = self.negative
        assert isinstance(branch, ObservationNegative)
        past = None
        if branch.uses_past:
            recorded = self.recorder.history.past()
            assert isinstance(recorded, Mapping)
            past = tile_rows(recorded, batch_size(batch))
        return branch.condition(batch, past)

    def _past_path(self, call: int) -> str:
        stored = self._prefixes.get(call - self.recorder.delta_t)
        if self.mode == "cached" and stored is not None and stored[1] == self._recorded_signature():
            return "cached"
        return "batched"

    def _prune(self, call: int) -> None:
        oldest = call - self.recorder.delta_t
        for index in [i for i in self._prefixes if i < oldest]:
            del self._prefixes[index]

    def _recorded_signature(self) -> dict[str, tuple[Any, ...]]:
        current = self.recorder.history.frame(0)
        assert isinstance(current, Mapping)
        return signature(current)

    def _keep_prefix(self, call: int, context: _PrefixContext) -> None:
        if self.mode == "cached" and self.recorder.inside_call:
            self._prefixes[call] = (context, self._recorded_signature())

    def _tile_arguments(
        self, args: tuple[Any, ...], kwargs: dict[str, Any], rows: int
    ) -> tuple[tuple[Any, ...], dict[str, Any]]:
        """Repeat per-row call arguments (explicit noise, RTC's leftover chunk) for the 2B pass."""
        args, kwargs = list(args), dict(kwargs)
        position = self.family.noise_arg
        if position is not None and len(args) > position and isinstance(args[position], Tensor):
            args[position] = repeat_rows(args[position])
        for key in ("noise", "prev_chunk_left_over"):
            value = kwargs.get(key)
            if isinstance(value, Tensor) and value.dim() == 3 and value.shape[0] == rows:
                kwargs[key] = repeat_rows(value)
        return tuple(args), kwargs

    # ------------------------------------------------------------------ denoise_step replacements
    @staticmethod
    def _shared_noise(sample_noise: Callable[..., Tensor], rows: int) -> Callable[..., Tensor]:
        """Noise for B rows (the same RNG draws as unguided sampling), shared with the negative half."""

        def shared(shape: Any, device: Any) -> Tensor:
            shape = tuple(shape)
            if shape[0] != 2 * rows:
                return sample_noise(shape, device)
            return repeat_rows(sample_noise((rows, *shape[1:]), device))

        return shared

    def _weight(self, kwargs: Mapping[str, Any]) -> float:
        """The weight of this Euler step: progress p = 1 − t at flow time t (t runs from 1, noise, towards 0)."""
        if self.schedule == "constant":
            return self.w
        timestep = kwargs["timestep"]
        t = float(timestep.reshape(-1)[0]) if isinstance(timestep, Tensor) else float(timestep)
        return self.weight_at(round(min(max(1.0 - t, 0.0), 1.0), 6))  # t accumulates dt: k / N to ~1e-7

    def _capturing_step(self, denoise: Callable[..., Tensor], call: int, rows: int) -> Callable[..., Tensor]:
        captured = False

        def step(*args: Any, **kwargs: Any) -> Tensor:
            nonlocal captured
            _require_x_t(args, kwargs)
            if not captured:
                captured = True
                self._keep_prefix(call, _context_from_kwargs(kwargs, rows))
            return denoise(**kwargs)

        return step

    def _stacked_step(self, denoise: Callable[..., Tensor], call: int, rows: int) -> Callable[..., Tensor]:
        """2B rows in, both halves evaluated at the first half's x_t, the guided velocity out for both."""
        captured = False

        def step(*args: Any, **kwargs: Any) -> Tensor:
            nonlocal captured
            x_t = _require_x_t(args, kwargs)
            if not captured:
                captured = True
                self._keep_prefix(call, _context_from_kwargs(kwargs, rows))
            shared = repeat_rows(x_t[:rows])
            velocity = denoise(**{**kwargs, "x_t": shared})
            guided = guide(velocity[:rows], velocity[rows:], self._weight(kwargs))
            return torch.cat([guided, guided.detach()], dim=0)

        return step

    def _cached_step(
        self, denoise: Callable[..., Tensor], call: int, rows: int, past: _PrefixContext
    ) -> Callable[..., Tensor]:
        """B rows in; the action expert runs at 2B against [current prefix; cached past prefix]."""
        stacked: _PrefixContext | None = None

        def step(*args: Any, **kwargs: Any) -> Tensor:
            nonlocal stacked
            x_t = _require_x_t(args, kwargs)
            if stacked is None:
                current = _context_from_kwargs(kwargs)
                self._keep_prefix(call, _context_from_kwargs(kwargs, rows))
                if not current.compatible(past):
                    raise RuntimeError("cached prefix does not match the current prefix; use mode='batched'")
                stacked = current.stacked(past)
            doubled = {"x_t": repeat_rows(x_t), "timestep": repeat_rows(kwargs["timestep"])}
            velocity = denoise(**{**kwargs, **stacked.as_kwargs(), **doubled})
            return guide(velocity[:rows], velocity[rows:], self._weight(kwargs))

        return step

    def _timestep_step(self, denoise: Callable[..., Tensor]) -> Callable[..., Tensor]:
        """B rows in; one 2B pass over [t; t̃] on the same observation and x_t."""
        shift = self.negative
        assert isinstance(shift, TimestepNegative)
        doubled: _PrefixContext | None = None

        def step(*args: Any, **kwargs: Any) -> Tensor:
            nonlocal doubled
            x_t = _require_x_t(args, kwargs)
            rows = x_t.shape[0]
            if doubled is None:
                current = _context_from_kwargs(kwargs)
                doubled = _PrefixContext(
                    pad_masks=repeat_rows(current.pad_masks),
                    cache=repeat_cache(current.cache),
                    state=None if current.state is None else repeat_rows(current.state),
                )
            timestep = kwargs["timestep"]
            shifted = shift.shift(timestep, t_max=1.0)
            velocity = denoise(
                **{
                    **kwargs,
                    **doubled.as_kwargs(),
                    "x_t": repeat_rows(x_t),
                    "timestep": torch.cat([timestep, shifted.to(timestep)]),
                }
            )
            return guide(velocity[:rows], velocity[rows:], self._weight(kwargs))

        return step

    def _weak_context(
        self, batch: Mapping[str, Any], args: tuple[Any, ...], kwargs: dict[str, Any], rows: int
    ) -> tuple[Callable[..., Tensor], _PrefixContext]:
        """Run the weak policy's prefix on ``batch`` and stop at its first denoising step."""
        assert isinstance(self.negative, ModelNegative)
        weak = self.negative.model
        inner = weak.model
        denoise = inner.denoise_step
        entry = getattr(weak, self.family.chunk_entry)
        config = weak.config
        device = next(weak.parameters()).device
        placeholder = torch.zeros(rows, config.chunk_size, config.max_action_dim, device=device)

        def capture(*step_args: Any, **step_kwargs: Any) -> Tensor:
            _require_x_t(step_args, step_kwargs)
            raise _ContextCaptured(_context_from_kwargs(step_kwargs))

        patches = PatchSet("weak-model capture")
        try:
            patches.setattr(inner, "denoise_step", capture)
            weak_kwargs = {k: v for k, v in kwargs.items() if k not in ("noise", "prev_chunk_left_over")}
            if self.family.noise_arg is not None:
                entry(dict(batch), placeholder, **weak_kwargs)
            else:
                entry(dict(batch), noise=placeholder, **weak_kwargs)
        except _ContextCaptured as done:
            return denoise, done.context
        finally:
            patches.restore()
        raise RuntimeError("the weak policy finished sampling without calling denoise_step")

    def _weak_step(
        self, denoise: Callable[..., Tensor], weak: tuple[Callable[..., Tensor], _PrefixContext]
    ) -> Callable[..., Tensor]:
        """B rows in; the policy and the weak policy at the same x_t and flow time (two passes)."""
        weak_denoise, weak_context = weak

        def step(*args: Any, **kwargs: Any) -> Tensor:
            x_t = _require_x_t(args, kwargs)
            velocity = denoise(**kwargs)
            weak_velocity = weak_denoise(
                **weak_context.as_kwargs(),
                x_t=x_t.to(weak_context.pad_masks.device),
                timestep=kwargs["timestep"],
            )
            return guide(velocity, weak_velocity.to(velocity), self._weight(kwargs))

        return step


def apply_velocity_guidance(
    model: Any, w: float = DEFAULT_W, layers: Any = None, **options: Unpack[LeRobotGuidanceOptions]
) -> VelocityGuidanceHandle:
    """Make a LeRobot π0 / π0.5 / SmolVLA policy velocity-guided, in place.

    Args:
        model: a ``PI0Policy``, ``PI05Policy`` or ``SmolVLAPolicy``.
        w: guidance weight, finite and ≥ 0.
        layers: must be ``None``: layer selection belongs to activation steering (``method="activation"``).
        **options: see :class:`~sgac_vla.diffusion.base.LeRobotGuidanceOptions` (``negative``, ``delta_t``,
            ``mode="batched"|"cached"``, ``scale``, ``seed``, ``alpha``, ``keys``, ``weak_model``, ``schedule``:
            ``w`` over the Euler steps, progress p = 1 − t at flow time t).

    Returns:
        A :class:`VelocityGuidanceHandle`; ``remove()`` restores the policy exactly.

    Raises:
        ValueError: ``layers`` given, bad ``mode``, ``delta_t``, negative branch or weak model.
        TypeError: ``model`` is not a supported policy, or an unknown option.
    """
    family = flow_family(model)
    branch, mode = read_options(model, layers, options, weak_fields=("chunk_size", "max_action_dim"))
    if mode not in ("batched", "cached"):
        raise ValueError(f"mode must be 'batched' or 'cached', got {mode!r}")
    if mode == "cached" and not branch.uses_past:
        raise ValueError(
            f"mode='cached' reuses the past prefix and needs negative='past', got {branch.name!r}"
        )
    history = ObservationHistory(n_obs_steps=1, delta_t=branch.lag)
    patches = PatchSet(f"velocity guidance on {type(model).__name__}")
    handle = VelocityGuidanceHandle(
        model, patches, w, family=family, negative=branch, mode=mode, history=history,  # type: ignore[arg-type]
        schedule=options.get("schedule", "constant"),
    )
    with patches.installing():
        handle.claim(model)
        _install_entry_points(model, family, handle)
    return handle


def _install_entry_points(policy: Any, family: FlowFamily, handle: VelocityGuidanceHandle) -> None:
    """Patch the chunk entry (guidance), the public entry points (recording) and ``reset``."""
    original_chunk = getattr(policy, family.chunk_entry)

    def guided_chunk(batch: Mapping[str, Any], *args: Any, **kwargs: Any) -> Tensor:
        return handle.sample_chunk(original_chunk, batch, *args, **kwargs)

    if family.chunk_entry == "predict_action_chunk":
        predict = guided_chunk
    else:
        handle.patches.setattr(policy, family.chunk_entry, guided_chunk)
        predict = policy.predict_action_chunk
    handle.install_recording({"predict_action_chunk": predict, "select_action": policy.select_action})
