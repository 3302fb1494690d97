"""Policy sources for ``sgac-eval --policy``: what produces action chunks for an episode.

A source is resolved once per process from the ``--policy`` string and then bound to each environment:

=====================  ====================================================================================
``--policy`` value     source
=====================  ====================================================================================
``default``            the built-in policy: the LeRobot checkpoint under ``eval_libero/assets/default_policy``;
                       while none is shipped, the scripted expert (a notice is printed)
``moving``             the second built-in policy, trained with a moving plate (``assets/moving_policy``)
``camera``             the built-in camera policy: a SmolVLA (π0 family) trained here from both cameras, the state
                       and the task text (``assets/camera_policy``, docs/camera_policy.md)
``scripted``           :class:`~eval_libero.sim.expert.ScriptedExpert`, its action repeated over the chunk
a directory            a LeRobot policy checkpoint (``config.json`` + weights, saved by ``save_pretrained``)
``py:module:factory``  a plugin: ``factory(**policy_options)`` returns a chunk policy (see below)
=====================  ====================================================================================

Every bound policy is an :class:`EpisodePolicy`: ``observe(obs)`` is called at every control step (so history-
conditioned models see every frame even when an executor queries them only every ``h`` steps),
``__call__(obs)`` returns a chunk ``(1, H, 7)`` (float32 tensor, on the model's device) and ``sample(obs, n)``
returns ``(1, n, H, 7)`` for BID.

A plugin factory returns either a callable ``obs -> (1, H, 7)`` array/tensor (``obs`` is the env's observation
dict, see :mod:`eval_libero.sim.env`) or an object that also has any of ``reset()``, ``observe(obs)``,
``sample(obs, n)``, ``obs_mode`` (``"lowdim"``/``"camera"``), ``model`` (a torch module that
:func:`sgac_vla.apply_self_guidance` can guide) and ``horizon`` (its chunk length H, so executor parameters are
checked before the first episode). The factory is called once per worker process, for the whole run.
"""

from __future__ import annotations

import importlib
import sys
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from eval_libero.sim.conventions import (
    LEROBOT_CONVENTIONS,
    Convention,
    check_convention,
    check_features,
    detect_convention,
)
from eval_libero.sim.env import LiberoSpatialEnv, ObsMode
from eval_libero.sim.env_defaults import check_env_defaults
from eval_libero.sim.tasks import ACTION_DIM
from sgac_vla.diffusion.base import adapter_of_type, policy_types
from sgac_vla.executors import ActionStats

__all__ = [
    "DEFAULT_POLICY_DIR",
    "BUILTIN_POLICY_DIRS",
    "CAMERA_POLICY_DIR",
    "PUSHT_POLICY_DIR",
    "MOVING_POLICY_DIR",
    "CheckpointConfigError",
    "EpisodePolicy",
    "LeRobotSource",
    "PluginSource",
    "PolicySource",
    "FLOW_POLICY_TYPES",
    "RTC_POLICY_TYPES",
    "ScriptedSource",
    "action_stats_of",
    "default_policy_source",
    "files_sha256",
    "resolve_policy",
]

DEFAULT_POLICY_DIR = Path(__file__).resolve().parent / "assets" / "default_policy"
MOVING_POLICY_DIR = Path(__file__).resolve().parent / "assets" / "moving_policy"
"""The second built-in policy (``--policy moving``): the same model, trained on demonstrations recorded while the
plate moves (docs/default_policy.md)."""
CAMERA_POLICY_DIR = Path(__file__).resolve().parent / "assets" / "camera_policy"
PUSHT_POLICY_DIR = Path(__file__).resolve().parent / "assets" / "pusht_policy"
"""The built-in Push-T policy (``--policy pusht``, ``--benchmark pusht``; docs/pusht_policy.md)."""
"""The built-in camera policy (``--policy camera``): LeRobot's SmolVLA trained here on the camera demonstrations
(docs/camera_policy.md); it carries its VLM description (``vlm/``) and its env settings (``sgac_env.json``)."""
BUILTIN_POLICY_DIRS = {"moving": MOVING_POLICY_DIR, "camera": CAMERA_POLICY_DIR, "pusht": PUSHT_POLICY_DIR}
"""The ``--policy`` names of the built-in checkpoints besides ``default`` (which falls back to the scripted expert
while none is shipped)."""
ENV_DEFAULTS_FILE = "sgac_env.json"
"""A checkpoint's env settings (render passes, image size) beside its ``config.json``
(:meth:`PolicySource.env_defaults`)."""
BUNDLED_VLM_SUBDIR = "vlm"
"""A checkpoint's own VLM description (``SmolVLMConfig`` and processor) beside its weights."""
WEAK_SUBDIR = "weak"
"""Sub-folder of a checkpoint holding its weak model (BID's / AutoGuidance's), when it ships one."""
RTC_POLICY_TYPES = policy_types(rtc=True)
"""LeRobot policy types with real-time chunking (``predict_action_chunk(batch, inference_delay=k,
prev_chunk_left_over=...)``), from the library's table (:data:`sgac_vla.diffusion.base.LEROBOT_POLICIES`)."""
FLOW_POLICY_TYPES = policy_types("velocity")
"""LeRobot's flow-matching policies (the library's velocity-guided families): the harness stacks N environments'
rows into one ``predict_action_chunk``."""
_CHECKPOINT_FILES = ("*.json", "*.safetensors", "*.bin", "*.pt", "*.pth", "*.model")
"""The checkpoint files whose bytes identify a policy (config, weights, processors, tokenizers)."""
_NOT_IDENTITY = frozenset({"train_log.json"})


class EpisodePolicy(ABC):
    """A chunk policy bound to one environment.

    Attributes:
        model: the torch module self-guidance applies to, or ``None`` (SG methods then refuse to run).
    """

    model: Any = None
    weak_checkpoint: str | None = None
    """The weak checkpoint the policy ships (``<checkpoint>/weak``), used by BID and AutoGuidance when their
    ``weak_checkpoint`` parameter is ``null``."""
    action_stats: ActionStats | None = None
    """The statistics the checkpoint normalises its actions with (``(7,)`` tensors, env units), AC's comparison
    space under ``stats: checkpoint``; ``None`` when the policy has none (the scripted expert, plugins)."""

    def reset(self) -> None:
        """Start a new episode."""

    def observe(self, obs: Mapping[str, Any]) -> None:
        """See the observation of the current control step (called every step, before any query)."""

    def attach(self, handle: Any) -> None:
        """The live guidance handle on :attr:`model` (``None``: none), for a policy that records observations for
        it; hooks-based guidance needs nothing here."""

    @abstractmethod
    def __call__(self, obs: Mapping[str, Any]) -> Tensor:
        """One action chunk for the current step, ``(1, H, 7)``."""

    def sample(self, obs: Mapping[str, Any], n: int) -> Tensor:
        """``n`` chunks for the current step, ``(1, n, H, 7)``; by default ``n`` independent calls."""
        return torch.stack([self(obs)[0] for _ in range(n)], dim=0).unsqueeze(0)

    def sample_with(self, model: Any, obs: Mapping[str, Any], n: int) -> Tensor:
        """``n`` chunks from another ``model`` (BID's weak policy) on this policy's inputs, ``(1, n, H, 7)``."""
        raise ValueError(
            f"{type(self).__name__} cannot sample from a second model; BID's weak checkpoint needs a LeRobot "
            "checkpoint policy (--policy DIR or the built-in one)"
        )

    def chunk_rtc(
        self,
        obs: Mapping[str, Any],
        inference_delay: int,
        prev_chunk_left_over: Tensor | None,
        options: Mapping[str, Any],
    ) -> Tensor:
        """One chunk ``(1, H, 7)`` by real-time chunking (RTC): its first ``inference_delay`` actions inpainted
        onto ``prev_chunk_left_over`` ``(1, T, 7)`` (env units; ``None``: no guidance), with LeRobot's
        ``RTCConfig(**options)``. Only LeRobot π0 / π0.5 / SmolVLA checkpoints implement it."""
        raise ValueError(
            f"{type(self).__name__} has no real-time chunking; method 'rtc' needs a LeRobot pi0 / pi05 / smolvla "
            "checkpoint"
        )


class PolicySource(ABC):
    """Resolved ``--policy`` value; picklable, so worker processes rebuild the policy themselves.

    A worker calls :meth:`load_shared` once for a whole run (the model: for a multi-GB VLA the load costs more
    than the episodes) and then :meth:`bind_shared` once per environment (per task).
    """

    obs_mode: ObsMode = "lowdim"
    convention: Convention = "lowdim"
    """The observation layout the policy reads (:mod:`eval_libero.sim.conventions`)."""

    @property
    def row_family(self) -> str | None:
        """How several environments' rows share one model call: ``"epsilon"`` (a LeRobot DiffusionPolicy: N rows
        through its denoiser), ``"velocity"`` (π0 / π0.5 / SmolVLA: N rows in one ``predict_action_chunk``), or
        ``None`` (one call per asking row); guided methods batch only with a family. The library's table
        (:data:`sgac_vla.diffusion.base.LEROBOT_POLICIES`) says which checkpoint is which."""
        return None

    @abstractmethod
    def bind(self, env: LiberoSpatialEnv) -> EpisodePolicy:
        """The policy for episodes in ``env`` (loads whatever it needs)."""

    def n_action_steps(self) -> int | None:
        """The actions the policy was trained to execute per chunk (OL's default ``h``), ``None`` if unknown."""
        return None

    def weak_checkpoint(self) -> str | None:
        """The weak checkpoint shipped with the policy (a LeRobot checkpoint folder ``<checkpoint>/weak``: an early
        snapshot of the same training run), or ``None``. BID and AutoGuidance use it when their
        ``weak_checkpoint`` parameter is ``null``, so the built-in policy runs ``bid`` and ``ag`` with no flag."""
        return None

    def load_shared(self) -> Any:
        """What a worker loads once and shares between its environments (the model); ``None`` by default.

        Raises whatever loading raises (a corrupt checkpoint): the CLI calls it before the first episode.
        """
        return None

    def bind_shared(self, env: LiberoSpatialEnv, shared: Any) -> EpisodePolicy:
        """The policy for episodes in ``env`` built on ``shared`` (from :meth:`load_shared`, not reloaded)."""
        return self.bind(env)

    def chunk_horizon(self, shared: Any) -> int | None:
        """The chunk length H the policy returns (``None`` when it cannot be known before the first call)."""
        return None

    def action_stats(self) -> ActionStats | None:
        """What :attr:`EpisodePolicy.action_stats` of a bound policy will be, read before any episode (``None``:
        the policy has no action normalisation statistics)."""
        return None

    def env_defaults(self) -> dict[str, Any]:
        """The env settings the policy was trained with, used where the config leaves them ``null``:
        ``render`` (a preset name or mapping) and ``image_size`` (px). Empty by default: LIBERO's own scene and the
        convention's image size."""
        return {}

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """Name and parameters, for result logs."""

    def identity(self) -> dict[str, Any]:
        """Everything about the policy that changes an episode's outcome, as plain data (for the run's setup).

        By default :meth:`describe`; checkpoints add the hash of their files.
        """
        return self.describe()

    @property
    def guidable(self) -> bool:
        """Whether SG methods can run with this source (it has a model to guide)."""
        return False

    @property
    def supports_rtc(self) -> bool:
        """Whether method ``rtc`` (real-time chunking) can run with this source (LeRobot π0 / π0.5 / SmolVLA)."""
        return False

    @property
    def has_ddim_sampler(self) -> bool:
        """Whether AC's ``probe`` can stop this source's sampler early (a LeRobot DiffusionPolicy)."""
        return False


def files_sha256(folder: str | Path, patterns: tuple[str, ...] = _CHECKPOINT_FILES) -> str:
    """SHA-256 over the names and bytes of the files in ``folder`` matching ``patterns`` (sorted by name)."""
    import hashlib

    digest = hashlib.sha256()
    root = Path(folder)
    names = sorted(
        {p.name for pattern in patterns for p in root.glob(pattern) if p.is_file() and p.name not in _NOT_IDENTITY}
    )
    for name in names:
        digest.update(name.encode() + b"\0")
        with (root / name).open("rb") as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                digest.update(block)
        digest.update(b"\0")
    return digest.hexdigest()


# ---------------------------------------------------------------------------------------------- scripted
class _ScriptedPolicy(EpisodePolicy):
    def __init__(self, env: LiberoSpatialEnv, horizon: int) -> None:
        from eval_libero.sim.expert import ScriptedExpert

        self.expert = ScriptedExpert(env)
        self.horizon = horizon

    def reset(self) -> None:
        self.expert.reset()

    def __call__(self, obs: Mapping[str, Any]) -> Tensor:
        action = torch.as_tensor(self.expert.act(), dtype=torch.float32)
        return action.expand(1, self.horizon, ACTION_DIM).clone()

    def sample(self, obs: Mapping[str, Any], n: int) -> Tensor:
        return self(obs).unsqueeze(1).expand(1, n, self.horizon, ACTION_DIM).clone()


@dataclass(frozen=True)
class ScriptedSource(PolicySource):
    """The scripted expert as a chunk policy: its closed-loop action for now, repeated ``horizon`` times.

    Open-loop executors therefore hold the expert's action for ``h`` steps, which is what chunking does to a
    reactive controller. It has no generative model: self-guidance does not apply to it.
    """

    horizon: int = 16

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {self.horizon!r}")

    def bind(self, env: LiberoSpatialEnv) -> EpisodePolicy:
        return _ScriptedPolicy(env, self.horizon)

    def chunk_horizon(self, shared: Any) -> int | None:
        return self.horizon

    def describe(self) -> dict[str, Any]:
        return {"policy": "scripted", "horizon": self.horizon}


# ---------------------------------------------------------------------------------------------- LeRobot
class CheckpointConfigError(ValueError):
    """A checkpoint's ``config.json`` cannot be read (the message says why)."""


def _to_tensor_frame(obs: Mapping[str, Any]) -> dict[str, Any]:
    frame: dict[str, Any] = {}
    for key, value in obs.items():
        if key.startswith("observation.images."):
            frame[key] = torch.from_numpy(np.ascontiguousarray(value)).permute(2, 0, 1).float() / 255.0
        elif key.startswith("observation."):
            frame[key] = torch.as_tensor(np.asarray(value), dtype=torch.float32)
        elif key == "task":
            frame[key] = value
    return frame


class _LeRobotPolicy(EpisodePolicy):
    """A LeRobot checkpoint on env observations, through the chunk source :class:`SGACPolicy` uses.

    ``observe`` preprocesses the env observation into a LeRobot batch and hands it to
    :class:`~sgac_vla.diffusion.source.LeRobotChunks`, which records it for a live guidance (so the SG past
    window carries it too) and queues it into a DiffusionPolicy's own observation window; chunks are
    postprocessed to env units (float32), so executors compare and blend actions in the env's action space.

    The batch keeps **every tensor the checkpoint's preprocessor produces** (images, state, and the language
    tokens / attention mask its tokenizer step writes, which π0 / π0.5 / SmolVLA read instead of the task text)
    plus the task strings. Under the ``lerobot`` convention the env observation already is what LeRobot's eval
    loop hands a preprocessor (batched tensors and ``task``); under ``lowdim`` it is converted to tensors first.
    """

    def __init__(
        self,
        policy: Any,
        preprocess: Callable[..., Any],
        postprocess: Callable[..., Any],
        convention: Convention = "lowdim",
    ) -> None:
        from sgac_vla.diffusion.source import LeRobotChunks

        self.model = policy
        self.action_stats = action_stats_of(postprocess)
        self._pre = preprocess
        self._convention = convention
        self._source = LeRobotChunks(policy, postprocess=lambda chunk: postprocess(chunk).to(torch.float32))
        self._batch: dict[str, Any] | None = None

    def reset(self) -> None:
        self._batch = None
        self._source.reset()

    def attach(self, handle: Any) -> None:
        self._source.attach(handle)

    def preprocess(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """The LeRobot batch of one env observation: every preprocessor tensor ``(1, ...)`` and ``task``
        (a list of one string). The batched runner stacks these rows itself."""
        frame = dict(obs) if self._convention in LEROBOT_CONVENTIONS else _to_tensor_frame(obs)
        batch = self._pre(frame)
        inputs: dict[str, Any] = {k: v for k, v in batch.items() if isinstance(v, Tensor) and k != "action"}
        task = batch.get("task", obs.get("task"))
        if isinstance(task, str):
            task = [task]
        if isinstance(task, list) and all(isinstance(t, str) for t in task):
            inputs["task"] = list(task)
        return inputs

    def observe(self, obs: Mapping[str, Any]) -> None:
        inputs = self.preprocess(obs)
        self._source.observe(inputs)
        self._batch = inputs

    def _current(self) -> dict[str, Any]:
        if self._batch is None:
            raise RuntimeError("observe() the control step's observation before asking for a chunk")
        return self._batch

    def __call__(self, obs: Mapping[str, Any]) -> Tensor:
        return self._source(self._current())

    def sample(self, obs: Mapping[str, Any], n: int) -> Tensor:
        return self._source.sample(self._current(), n)

    def sample_with(self, model: Any, obs: Mapping[str, Any], n: int) -> Tensor:
        # the weak checkpoint comes from the same training run: same features and normalisation statistics
        return self._source.sample_with(model, self._current(), n)

    def chunk_rtc(
        self,
        obs: Mapping[str, Any],
        inference_delay: int,
        prev_chunk_left_over: Tensor | None,
        options: Mapping[str, Any],
    ) -> Tensor:
        """RTC through LeRobot's own implementation: ``RTCConfig(**options)`` is set on the model for this call
        only (``init_rtc_processor``; restored after), the leftover is normalised by the checkpoint's own
        ``NormalizerProcessorStep`` (the model inpaints in its normalised action space) and passed to
        ``predict_action_chunk`` with ``inference_delay``."""
        from lerobot.policies.rtc.configuration_rtc import RTCConfig

        if getattr(self.model.config, "type", None) not in RTC_POLICY_TYPES:
            return super().chunk_rtc(obs, inference_delay, prev_chunk_left_over, options)
        kwargs: dict[str, Any] = {"inference_delay": int(inference_delay)}
        if prev_chunk_left_over is not None:
            kwargs["prev_chunk_left_over"] = self._normalized_actions(prev_chunk_left_over)
        from lerobot.configs import RTCAttentionSchedule

        settings = dict(options)
        if isinstance(settings.get("prefix_attention_schedule"), str):
            settings["prefix_attention_schedule"] = RTCAttentionSchedule(settings["prefix_attention_schedule"])
        config = self.model.config
        saved = config.rtc_config
        config.rtc_config = RTCConfig(**settings)
        self.model.init_rtc_processor()
        try:
            return self._source(self._current(), **kwargs)
        finally:
            config.rtc_config = saved
            self.model.init_rtc_processor()

    def _normalized_actions(self, actions: Tensor) -> Tensor:
        """Env-unit actions ``(1, T, 7)`` in the model's normalised action space (the preprocessor's statistics)."""
        from lerobot.processor import NormalizerProcessorStep, TransitionKey, create_transition

        steps = [s for s in getattr(self._pre, "steps", ()) if isinstance(s, NormalizerProcessorStep)]
        if not steps:
            return actions
        device = next(self.model.parameters()).device
        out = steps[0](create_transition(action=actions.to(device)))[TransitionKey.ACTION]
        return out.to(torch.float32)


@dataclass(frozen=True)
class LeRobotSource(PolicySource):
    """A LeRobot policy checkpoint directory (``config.json`` and weights, plus its saved processors).

    The directory is read offline (``local_files_only``). The policy's input features decide the observation
    mode: any ``observation.images.*`` feature selects ``camera``. ``num_inference_steps`` overrides the
    checkpoint's denoising steps (the config's ``policy.ddim_steps``).

    The observation ``convention`` is detected from the checkpoint's input features (after ``rename_map``:
    environment key → policy key, applied by the checkpoint's own rename step as ``lerobot-eval --rename_map``
    does) unless given; a checkpoint whose features the convention does not provide is refused here, before any
    episode (:func:`~eval_libero.sim.conventions.check_features`).

    ``full_chunk`` (default): a DiffusionPolicy returns its whole predicted future, ``horizon − n_obs_steps + 1``
    actions (15 for H = 16, two observations), instead of the ``n_action_steps`` it was trained to execute. The
    executors then decide how much of it runs, as in the paper: OL executes ``h = 8``, AC appends the chunk's
    last action, EMA blends the whole overlap, and BID's backward coherence has a prior (the unexecuted tail).
    The first 8 actions are the same either way, so OL and CL behave exactly as with the trained setting.

    A SmolVLA checkpoint with a ``vlm/`` folder (its VLM's config and tokenizer, as
    :mod:`eval_libero.training.train_camera_policy` writes) reads them from there, wherever the checkpoint lies:
    ``vlm_model_name`` and the tokenizer step are pointed at it when loading.
    """

    path: str
    device: str | None = None
    num_inference_steps: int | None = None
    full_chunk: bool = True
    convention: Convention | None = None  # type: ignore[assignment]
    rename_map: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        steps = self.num_inference_steps
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
            raise ValueError(f"ddim_steps (denoising steps) must be an int >= 1 or null, got {steps!r}")
        folder = Path(self.path)
        if not folder.is_dir():
            raise ValueError(f"policy checkpoint directory {self.path!r} does not exist")
        if not (folder / "config.json").is_file():
            raise ValueError(f"{self.path!r} is not a LeRobot checkpoint: no config.json in it")
        renames = self.rename_map
        if not isinstance(renames, Mapping) or not all(isinstance(k, str) and isinstance(v, str)
                                                       for k, v in renames.items()):
            raise ValueError(f"policy.rename_map must map environment keys to policy keys (strings), got {renames!r}")
        object.__setattr__(self, "rename_map", dict(renames))
        features = self._config().get("input_features") or {}
        if self.convention is None:
            object.__setattr__(self, "convention", detect_convention(features, self.rename_map))
        else:
            check_convention(self.convention)
        check_features(features, self.convention, self.rename_map, where=f"checkpoint {self.path!r}")  # type: ignore[arg-type]

    def _config(self) -> dict[str, Any]:
        import json

        try:
            config = json.loads((Path(self.path) / "config.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise CheckpointConfigError(f"config.json of {self.path!r} is not readable JSON: {exc}") from None
        if not isinstance(config, dict):
            raise CheckpointConfigError(f"config.json of {self.path!r} is not a JSON object")
        return config

    @property
    def obs_mode(self) -> ObsMode:  # type: ignore[override]
        if self.convention != "lowdim":
            return "camera"
        features = self._config().get("input_features") or {}
        return "camera" if any(k.startswith("observation.images.") for k in features) else "lowdim"

    def env_defaults(self) -> dict[str, Any]:
        """The checkpoint's ``sgac_env.json`` (:data:`ENV_DEFAULTS_FILE`: ``render``, ``image_size``, as the camera
        policy's trainer writes them from its demonstrations), or nothing; a malformed one raises ``ValueError``
        naming the file and key."""
        import json

        file = Path(self.path) / ENV_DEFAULTS_FILE
        if not file.is_file():
            return {}
        try:
            values = json.loads(file.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ValueError(f"{file}: not readable JSON ({exc})") from None
        return check_env_defaults(values, str(file))

    def n_action_steps(self) -> int | None:
        steps = self._config().get("n_action_steps")
        return steps if isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1 else None

    @property
    def guidable(self) -> bool:
        return True

    @property
    def supports_rtc(self) -> bool:
        return self._config().get("type") in RTC_POLICY_TYPES

    @property
    def policy_type(self) -> str | None:
        """The checkpoint's LeRobot policy type (``config.json``'s ``type``: ``diffusion``, ``smolvla``, ...)."""
        kind = self._config().get("type")
        return kind if isinstance(kind, str) else None

    @property
    def row_family(self) -> str | None:  # type: ignore[override]
        return adapter_of_type(self.policy_type)

    @property
    def has_ddim_sampler(self) -> bool:
        return self._config().get("type") == "diffusion"

    def load(self) -> tuple[Any, Callable[..., Any], Callable[..., Any]]:
        """The policy (eval mode, on ``device`` or its config's device) and its pre/post-processors."""
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        config = PreTrainedConfig.from_pretrained(self.path, local_files_only=True)
        device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
        config.device = device
        if self.num_inference_steps is not None and hasattr(config, "num_inference_steps"):
            config.num_inference_steps = self.num_inference_steps
        if self.full_chunk and config.type == "diffusion":
            config.n_action_steps = config.horizon - config.n_obs_steps + 1
        overrides: dict[str, Any] = {"device_processor": {"device": device}}
        bundled = Path(self.path) / BUNDLED_VLM_SUBDIR
        if hasattr(config, "vlm_model_name") and (bundled / "config.json").is_file():
            # a checkpoint that carries its VLM's config and tokenizer (the camera policy trained here) loads them
            # from where it lies now, not from the path it was trained at
            config.vlm_model_name = str(bundled.resolve())
            overrides["tokenizer_processor"] = {"tokenizer_name": str(bundled.resolve())}
        policy = get_policy_class(config.type).from_pretrained(self.path, config=config, local_files_only=True)
        policy.to(device).eval()
        if self.rename_map:
            overrides["rename_observations_processor"] = {"rename_map": dict(self.rename_map)}
        pre, post = make_pre_post_processors(config, pretrained_path=self.path, preprocessor_overrides=overrides)
        return policy, pre, post

    def bind(self, env: LiberoSpatialEnv) -> EpisodePolicy:
        return self.bind_shared(env, self.load())

    def load_shared(self) -> tuple[Any, Callable[..., Any], Callable[..., Any]]:
        return self.load()

    def bind_shared(self, env: LiberoSpatialEnv, shared: Any) -> EpisodePolicy:
        policy = _LeRobotPolicy(*shared, convention=self.convention)  # type: ignore[arg-type]
        policy.weak_checkpoint = self.weak_checkpoint()
        return policy

    def weak_checkpoint(self) -> str | None:  # type: ignore[override]
        weak = Path(self.path) / WEAK_SUBDIR
        return str(weak) if (weak / "config.json").is_file() else None

    def action_stats(self) -> ActionStats | None:  # type: ignore[override]
        """From the saved postprocessor alone (no model load)."""
        from lerobot.processor import PolicyProcessorPipeline
        from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME

        name = f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json"
        if not (Path(self.path) / name).is_file():
            return None
        return action_stats_of(PolicyProcessorPipeline.from_pretrained(self.path, name, local_files_only=True))

    def chunk_horizon(self, shared: Any) -> int | None:
        config = shared[0].config
        if config.type == "diffusion":  # predict_action_chunk returns n_action_steps actions
            return int(config.n_action_steps)
        if config.type in ("pi0", "pi05", "smolvla"):  # ... and these their whole chunk
            return int(config.chunk_size)
        return None

    def describe(self) -> dict[str, Any]:
        return {"policy": "lerobot", "path": str(Path(self.path).resolve())}

    def identity(self) -> dict[str, Any]:
        device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
        return {
            **self.describe(),
            "files_sha256": files_sha256(self.path),
            **({"weak_sha256": files_sha256(weak)} if (weak := self.weak_checkpoint()) is not None else {}),
            "ddim_steps": self.num_inference_steps,
            "full_chunk": self.full_chunk,
            "device": torch.device(device).type,
            # at their defaults these stay out, as in EnvSettings.outcome_fields: setups recorded before they
            # existed still match
            **({"convention": self.convention} if self.convention != "lowdim" else {}),
            **({"rename_map": dict(self.rename_map)} if self.rename_map else {}),
        }


def action_stats_of(postprocessor: Any) -> ActionStats | None:
    """The statistics a LeRobot postprocessor un-normalises ``action`` with (its ``UnnormalizerProcessorStep``),
    as :class:`~sgac_vla.executors.ActionStats` of ``(D,)`` float32 tensors in env units.

    ``MEAN_STD`` gives mean / std; ``MIN_MAX`` min / max; ``QUANTILES`` (``QUANTILE10``) the q01 / q99 (q10 / q90)
    range as min / max, which is the same affine map onto [−1, 1]. ``None`` when there is no such step, the action
    is not normalised (``IDENTITY``) or its statistics are missing.
    """
    from lerobot.configs.types import FeatureType, NormalizationMode
    from lerobot.processor import UnnormalizerProcessorStep

    names = {
        NormalizationMode.MEAN_STD: ("mean", "std"),
        NormalizationMode.MIN_MAX: ("min", "max"),
        NormalizationMode.QUANTILES: ("q01", "q99"),
        NormalizationMode.QUANTILE10: ("q10", "q90"),
    }
    for step in getattr(postprocessor, "steps", ()):
        if not isinstance(step, UnnormalizerProcessorStep):
            continue
        keys = names.get(step.norm_map.get(FeatureType.ACTION, NormalizationMode.IDENTITY))
        stats = (step.stats or {}).get("action") or {}
        if keys is None or not all(k in stats for k in keys):
            return None
        a, b = (torch.as_tensor(stats[k]).detach().to("cpu", torch.float32).reshape(-1) for k in keys)
        return ActionStats(mean=a, std=b) if keys[0] == "mean" else ActionStats(min=a, max=b)
    return None


# ---------------------------------------------------------------------------------------------- plugin
class _PluginPolicy(EpisodePolicy):
    def __init__(self, impl: Any) -> None:
        if not callable(impl):
            raise TypeError(f"the plugin factory must return a callable chunk policy, got {type(impl).__name__}")
        self.impl = impl
        self.model = getattr(impl, "model", None)

    def reset(self) -> None:
        if hasattr(self.impl, "reset"):
            self.impl.reset()

    def observe(self, obs: Mapping[str, Any]) -> None:
        if hasattr(self.impl, "observe"):
            self.impl.observe(obs)

    def __call__(self, obs: Mapping[str, Any]) -> Tensor:
        return torch.as_tensor(self.impl(obs), dtype=torch.float32)

    def sample(self, obs: Mapping[str, Any], n: int) -> Tensor:
        if hasattr(self.impl, "sample"):
            return torch.as_tensor(self.impl.sample(obs, n), dtype=torch.float32)
        return super().sample(obs, n)


@dataclass(frozen=True)
class PluginSource(PolicySource):
    """``py:module:factory``: ``module.factory(**options)`` returns the chunk policy (loaded once per worker).

    The factory may declare ``obs_mode`` (``"lowdim"`` / ``"camera"``) and ``convention`` (``"lowdim"``,
    ``"lerobot"`` or ``"oft"``: OpenVLA-OFT's ``full_image`` / ``wrist_image`` / ``state`` inputs); the config's
    ``policy.convention`` overrides it. ``lerobot`` and ``oft`` render both cameras.
    """

    module: str
    factory: str
    options: Mapping[str, Any] = field(default_factory=dict)
    obs_mode: ObsMode = "lowdim"
    convention: Convention | None = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        fn = self._factory()
        name = f"plugin {self.module}:{self.factory}"
        convention = self.convention if self.convention is not None else getattr(fn, "convention", "lowdim")
        object.__setattr__(self, "convention", check_convention(convention, f"{name}: convention"))
        mode = getattr(fn, "obs_mode", self.obs_mode)
        if mode not in ("lowdim", "camera"):
            raise ValueError(f"{name} declares obs_mode {mode!r}")
        object.__setattr__(self, "obs_mode", "camera" if convention != "lowdim" else mode)

    def _factory(self) -> Callable[..., Any]:
        try:
            module = importlib.import_module(self.module)
        except ImportError as exc:
            raise ValueError(f"--policy py:{self.module}:{self.factory}: cannot import {self.module!r}: {exc}") from exc
        fn = getattr(module, self.factory, None)
        if not callable(fn):
            raise ValueError(
                f"--policy py:{self.module}:{self.factory}: {self.module!r} has no callable {self.factory!r}"
            )
        return fn

    @property
    def guidable(self) -> bool:
        return bool(getattr(self._factory(), "guidable", False))

    def bind(self, env: LiberoSpatialEnv) -> EpisodePolicy:
        return _PluginPolicy(self.load_shared())

    def load_shared(self) -> Any:
        return self._factory()(**dict(self.options))

    def bind_shared(self, env: LiberoSpatialEnv, shared: Any) -> EpisodePolicy:
        return _PluginPolicy(shared)

    def chunk_horizon(self, shared: Any) -> int | None:
        horizon = getattr(shared, "horizon", None)
        return horizon if isinstance(horizon, int) and not isinstance(horizon, bool) else None

    def describe(self) -> dict[str, Any]:
        return {"policy": f"py:{self.module}:{self.factory}", "options": dict(self.options)}

    def identity(self) -> dict[str, Any]:
        import hashlib

        module = sys.modules.get(self.module) or importlib.import_module(self.module)
        path = getattr(module, "__file__", None)
        code = hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else None
        return {**self.describe(), "module_sha256": code}


# ---------------------------------------------------------------------------------------------- resolution
def default_policy_source(
    horizon: int = 16,
    device: str | None = None,
    quiet: bool = False,
    num_inference_steps: int | None = None,
    full_chunk: bool = True,
) -> PolicySource:
    """The built-in policy: the shipped LeRobot checkpoint, or the scripted expert while none is shipped."""
    if (DEFAULT_POLICY_DIR / "config.json").is_file():
        return LeRobotSource(
            str(DEFAULT_POLICY_DIR), device=device, num_inference_steps=num_inference_steps, full_chunk=full_chunk
        )
    if not quiet:
        print(
            f"sgac-eval: no built-in policy checkpoint at {DEFAULT_POLICY_DIR}; using the scripted expert",
            file=sys.stderr,
        )
    return ScriptedSource(horizon=horizon)


def resolve_policy(
    spec: str | None,
    horizon: int = 16,
    device: str | None = None,
    options: Mapping[str, Any] | None = None,
    quiet: bool = False,
    num_inference_steps: int | None = None,
    full_chunk: bool = True,
    convention: Convention | None = None,
    rename_map: Mapping[str, str] | None = None,
) -> PolicySource:
    """Turn a ``--policy`` value into a :class:`PolicySource`; raises ``ValueError`` naming a bad value.

    Args:
        spec: ``None``/``"default"``, ``"moving"``, ``"camera"``, ``"pusht"``, ``"scripted"``, a checkpoint
            directory, or ``"py:module:factory"``.
        horizon: chunk length H for the scripted expert.
        device: torch device for checkpoint policies (default: CUDA when available).
        options: keyword arguments for a plugin factory.
        quiet: suppress the fallback notice of the default policy.
        num_inference_steps: denoising steps for checkpoint policies (``None``: the checkpoint's own).
        full_chunk: a diffusion checkpoint returns its whole predicted future (see :class:`LeRobotSource`).
        convention: the observation convention (``policy.convention``; ``None``: the checkpoint's or plugin's).
        rename_map: environment key → policy key for a checkpoint (``policy.rename_map``).
    """
    if not isinstance(full_chunk, bool):
        raise ValueError(f"policy.full_chunk must be true or false, got {full_chunk!r}")
    if convention is not None:
        check_convention(convention)
    checkpoint = {"convention": convention, "rename_map": dict(rename_map or {})}
    if spec is None or spec == "default":
        if convention is None and not rename_map:
            return default_policy_source(horizon, device, quiet, num_inference_steps, full_chunk)
        return LeRobotSource(str(DEFAULT_POLICY_DIR), device, num_inference_steps, full_chunk, **checkpoint)
    if spec in BUILTIN_POLICY_DIRS:
        folder = BUILTIN_POLICY_DIRS[spec]
        if not (folder / "config.json").is_file():
            raise ValueError(f"--policy {spec}: no checkpoint at {folder} (this checkout ships none)")
        return LeRobotSource(str(folder), device, num_inference_steps, full_chunk, **checkpoint)
    if (spec == "scripted" or spec.startswith("py:")) and rename_map:
        raise ValueError(f"policy.rename_map applies to LeRobot checkpoints, not --policy {spec!r}")
    if spec == "scripted":
        if convention not in (None, "lowdim"):
            raise ValueError(f"policy.convention: the scripted expert reads the lowdim observation, got {convention!r}")
        return ScriptedSource(horizon=horizon)
    if spec.startswith("py:"):
        parts = spec.split(":")
        if len(parts) != 3 or not all(parts[1:]):
            raise ValueError(f"--policy {spec!r}: expected 'py:module:factory'")
        return PluginSource(parts[1], parts[2], dict(options or {}), convention=convention)
    path = Path(spec)
    if not path.exists():
        raise ValueError(
            f"--policy {spec!r}: no such checkpoint directory (expected 'default', 'moving', 'camera', 'pusht', "
            "'scripted', a LeRobot checkpoint directory or 'py:module:factory')"
        )
    try:
        return LeRobotSource(
            str(path), device=device, num_inference_steps=num_inference_steps, full_chunk=full_chunk, **checkpoint
        )
    except CheckpointConfigError as exc:
        raise ValueError(f"--policy {spec!r}: cannot load the policy: {exc}") from None

