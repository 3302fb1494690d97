"""Observation conventions: what the harness hands a policy, chosen per policy.

A LIBERO checkpoint was trained on one exact observation layout; evaluating it on another (other keys, another
state composition, unrotated images) measures the harness, not the policy. :class:`LiberoSpatialEnv
<eval_libero.sim.env.LiberoSpatialEnv>` therefore builds its observations in one of three conventions:

============  =====================================================================================================
convention    observation (per control step)
============  =====================================================================================================
``lowdim``    the harness's own layout (the built-in diffusion policy): numpy, unbatched. ``observation.state``
              (9,) = eef pos 3 + quaternion xyzw 4 + finger qpos 2, ``observation.environment_state`` (45,), and
              with cameras ``observation.images.agentview`` / ``.wrist`` (S, S, 3) uint8, upright. Render 128 px,
              at most 220 steps.
``lerobot``   exactly what LeRobot 0.7's ``lerobot-eval --env.type=libero`` hands a policy's preprocessor: the
              raw LIBERO observation goes through LeRobot's own code — ``LiberoEnv._format_raw_obs`` (camera
              mapping ``agentview_image`` → ``image``, ``robot0_eye_in_hand_image`` → ``image2``), the LIBERO
              integration's ``canonical_observation`` (LeRobot keys, images rotated 180° as uint8, state = eef
              pos + axis-angle of the quaternion + gripper qpos, float32), ``LocalVectorEnv``'s batching
              (``np.stack``), ``prepare_canonical_observation`` (uint8 HWC → float32 [0, 1] BCHW) and the
              LIBERO env processor (``LiberoEnvConfig.get_env_processors``, identity since 0.7). Batched torch
              tensors: ``observation.images.image`` / ``.image2`` (1, 3, S, S) float32 in [0, 1],
              ``observation.state`` (1, 8) float32 = eef pos 3 + axis-angle 3 + gripper qpos 2, and ``task`` =
              [instruction]. Render 360 px (LeRobot's LIBERO config), at most 280 steps (LeRobot's
              libero_spatial limit).
``lerobot_``  ``lerobot`` with the five objects' world positions appended to the state: ``observation.state``
``objects``   (1, 23) = LeRobot's 8 values, then bowl 1, bowl 2, cookies, ramekin, plate positions (m, 3 each),
              read from the same raw observation. For policies whose state carries object poses beside small
              camera images (π0's state holds up to 32 values); everything else is ``lerobot``'s.
``oft``       OpenVLA-OFT's ``run_libero_eval.py`` inputs (``prepare_observation`` before its resize): numpy,
              unbatched. ``full_image`` / ``wrist_image`` (256, 256, 3) uint8 rotated 180° (so OFT's own resize to
              224 runs once), ``state`` (8,) float64 = eef pos + ``quat2axisangle(quat)`` + gripper qpos, ``task``
              (the instruction string). Render 256 px, at most 220 steps.
``pusht``     not LIBERO's: the Push-T benchmark's (:mod:`eval_libero.benchmarks.pusht`), Diffusion Policy's low-dim
              Push-T split as ``lerobot/pusht_keypoints``: ``observation.environment_state`` (18,) = 9 block
              keypoints (x, y px), ``observation.state`` (2,) = the agent's position (px), numpy, unbatched.
              At most 300 steps, 400 under ``move`` (BID's).
============  =====================================================================================================

Every convention also carries ``task_index`` (int) except ``lerobot``, whose dict holds nothing LeRobot's eval
loop would not hand over. A checkpoint's convention is detected from its ``input_features``
(:func:`detect_convention`): LeRobot's LIBERO image keys (after the ``rename_map``) or an 8-d state without an
environment state select ``lerobot`` (``lerobot_objects`` when that state is 23-d), Push-T's 18 + 2 ``pusht``;
anything else ``lowdim``. A benchmark names the conventions it provides (:mod:`eval_libero.benchmarks.base`).
:func:`check_features` then refuses, before any episode, a checkpoint whose inputs the chosen convention does not
provide (naming the feature and the shapes).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from eval_libero.sim.tasks import NUM_TASKS, OBJECT_NAMES, _suite

__all__ = [
    "CONVENTIONS",
    "CONVENTION_DEFAULTS",
    "LEROBOT_CONVENTIONS",
    "LEROBOT_IMAGE_KEYS",
    "LEROBOT_OBJECTS_STATE_DIM",
    "LEROBOT_STATE_DIM",
    "Convention",
    "ConventionDefaults",
    "LeRobotObservation",
    "check_convention",
    "check_features",
    "detect_convention",
    "feature_shapes",
    "oft_observation",
    "provided_features",
]

Convention = Literal["lowdim", "lerobot", "lerobot_objects", "oft", "pusht"]
CONVENTIONS: tuple[Convention, ...] = ("lowdim", "lerobot", "lerobot_objects", "oft", "pusht")
LEROBOT_CONVENTIONS: tuple[Convention, ...] = ("lerobot", "lerobot_objects")
"""The conventions built by LeRobot's own LIBERO observation path (:class:`LeRobotObservation`)."""

LEROBOT_IMAGE_KEYS: tuple[str, str] = ("observation.images.image", "observation.images.image2")
"""LeRobot's LIBERO camera keys: agentview, wrist."""
LEROBOT_STATE_DIM = 8
"""LeRobot's (and OFT's) LIBERO state: eef pos 3 + axis-angle 3 + gripper qpos 2."""
LEROBOT_OBJECTS_STATE_DIM = LEROBOT_STATE_DIM + 3 * len(OBJECT_NAMES)
"""``lerobot_objects``' state: LeRobot's 8 values and the five objects' positions (23)."""
LOWDIM_STATE_DIM = 9
LOWDIM_ENV_STATE_DIM = 45
PUSHT_KEYPOINTS_DIM = 18
"""Push-T's ``observation.environment_state``: Diffusion Policy's 9 block keypoints (x, y px), as
``lerobot/pusht_keypoints`` (:mod:`eval_libero.benchmarks.pusht`)."""
PUSHT_AGENT_DIM = 2
"""Push-T's ``observation.state``: the agent's position (x, y px)."""
LOWDIM_IMAGE_KEYS: tuple[str, str] = ("observation.images.agentview", "observation.images.wrist")
LIBERO_SUITE = "libero_spatial"


@dataclass(frozen=True)
class ConventionDefaults:
    """Parity defaults of a convention (used where the config leaves ``env.image_size`` / ``env.max_steps`` null).

    Attributes:
        render_size: camera height = width in pixels.
        max_steps: control steps per episode after the wait steps (``None``: the benchmark's per episode, Push-T's
            300, or 400 under ``move`` as BID's evaluation).
        renders: the convention always renders both cameras (``lowdim`` renders only for image policies).
    """

    render_size: int
    max_steps: int | None
    renders: bool


CONVENTION_DEFAULTS: dict[str, ConventionDefaults] = {
    "lowdim": ConventionDefaults(render_size=128, max_steps=220, renders=False),
    "lerobot": ConventionDefaults(render_size=360, max_steps=280, renders=True),
    "lerobot_objects": ConventionDefaults(render_size=360, max_steps=280, renders=True),
    "oft": ConventionDefaults(render_size=256, max_steps=220, renders=True),
    "pusht": ConventionDefaults(render_size=96, max_steps=None, renders=False),
}
"""LeRobot: ``LiberoEnv`` config (360 px) and ``TASK_SUITE_MAX_STEPS["libero_spatial"]`` (280); OFT:
``GenerateConfig.env_img_res`` (256) and ``TASK_MAX_STEPS["libero_spatial"]`` (220)."""


def check_convention(name: Any, where: str = "policy.convention") -> Convention:
    """Validate a convention name; raises ``ValueError`` naming ``where`` and the value."""
    if name not in CONVENTIONS:
        raise ValueError(f"{where} must be one of {', '.join(CONVENTIONS)}, got {name!r}")
    return name  # type: ignore[no-any-return]


# ---------------------------------------------------------------------------------------------- detection
def feature_shapes(input_features: Mapping[str, Any]) -> dict[str, tuple[int, ...]]:
    """``{key: shape}`` from a checkpoint's ``input_features`` (``config.json`` dicts or ``PolicyFeature``)."""
    out: dict[str, tuple[int, ...]] = {}
    for key, feature in input_features.items():
        shape = feature.get("shape") if isinstance(feature, Mapping) else getattr(feature, "shape", None)
        out[str(key)] = tuple(int(v) for v in shape) if shape is not None else ()
    return out


def _env_side(input_features: Mapping[str, Any], rename_map: Mapping[str, str] | None) -> dict[str, tuple[int, ...]]:
    """The checkpoint's features under the names the environment must emit (``rename_map``: env key → policy key,
    as ``lerobot-eval --rename_map``)."""
    inverse = {policy_key: env_key for env_key, policy_key in (rename_map or {}).items()}
    return {inverse.get(key, key): shape for key, shape in feature_shapes(input_features).items()}


def detect_convention(input_features: Mapping[str, Any], rename_map: Mapping[str, str] | None = None) -> Convention:
    """The convention a checkpoint expects, from its input features (after ``rename_map``).

    ``pusht`` when it reads Push-T's 18-d keypoints and 2-d agent position; ``lerobot`` when it reads
    ``observation.images.image`` / ``.image2``, or an 8-d ``observation.state`` and no
    ``observation.environment_state`` (a state-only LeRobot LIBERO policy); otherwise ``lowdim``. ``oft`` is never
    detected: OpenVLA-OFT checkpoints are not LeRobot checkpoints (a plugin declares it).
    """
    env = _env_side(input_features, rename_map)
    if env.get("observation.environment_state") == (PUSHT_KEYPOINTS_DIM,) and env.get("observation.state") == (
        PUSHT_AGENT_DIM,
    ):
        return "pusht"
    if any(key in env for key in LEROBOT_IMAGE_KEYS):
        return "lerobot_objects" if env.get("observation.state") == (LEROBOT_OBJECTS_STATE_DIM,) else "lerobot"
    state = env.get("observation.state")
    if state == (LEROBOT_STATE_DIM,) and "observation.environment_state" not in env:
        return "lerobot"
    return "lowdim"


def provided_features(convention: Convention, camera: bool = True) -> dict[str, tuple[int, ...] | None]:
    """Observation keys a convention hands a LeRobot policy, with per-frame shapes (``None``: any image size)."""
    if convention in LEROBOT_CONVENTIONS:
        state = LEROBOT_OBJECTS_STATE_DIM if convention == "lerobot_objects" else LEROBOT_STATE_DIM
        return {LEROBOT_IMAGE_KEYS[0]: None, LEROBOT_IMAGE_KEYS[1]: None, "observation.state": (state,)}
    if convention == "lowdim":
        out: dict[str, tuple[int, ...] | None] = {
            "observation.state": (LOWDIM_STATE_DIM,),
            "observation.environment_state": (LOWDIM_ENV_STATE_DIM,),
        }
        if camera:
            out.update({key: None for key in LOWDIM_IMAGE_KEYS})
        return out
    if convention == "pusht":
        return {"observation.environment_state": (PUSHT_KEYPOINTS_DIM,), "observation.state": (PUSHT_AGENT_DIM,)}
    raise ValueError(
        "convention 'oft' hands OpenVLA-OFT's inputs (full_image, wrist_image, state) to a py:module:factory "
        "plugin; a LeRobot checkpoint needs 'lerobot' or 'lowdim'"
    )


def check_features(
    input_features: Mapping[str, Any],
    convention: Convention,
    rename_map: Mapping[str, str] | None = None,
    where: str = "the checkpoint",
) -> None:
    """Refuse a checkpoint whose inputs ``convention`` does not provide (before any episode runs).

    Raises:
        ValueError: naming ``where``, the missing or mis-shaped feature, the convention and what it provides, and
            the config keys that fix it (``policy.convention``, ``policy.rename_map``).
    """
    provided = provided_features(convention)
    env = _env_side(input_features, rename_map)
    for key, shape in env.items():
        if key not in provided:
            raise ValueError(
                f"{where} reads input feature {key!r}, which the {convention!r} observation convention does not "
                f"provide (it provides {sorted(provided)}); set policy.convention or map the key with "
                "policy.rename_map (environment key -> policy key)"
            )
        want = provided[key]
        if want is not None and shape != want:
            raise ValueError(
                f"{where} expects {key!r} of shape {list(shape)}, but the {convention!r} observation convention "
                f"provides {list(want)}; set policy.convention (lowdim: 9-d state, lerobot: 8-d state, "
                "lerobot_objects: 23-d state)"
            )


# ---------------------------------------------------------------------------------------------- builders
def lowdim_observation(
    raw: Mapping[str, Any], language: str, task: int, object_names: tuple[str, ...], camera: bool
) -> dict[str, Any]:
    """The ``lowdim`` convention (see the module table) from LIBERO's raw observation dict."""
    state = np.concatenate([raw["robot0_eef_pos"], raw["robot0_eef_quat"], raw["robot0_gripper_qpos"]])
    objects = [np.concatenate([raw[f"{n}_pos"], raw[f"{n}_quat"]]) for n in object_names]
    one_hot = np.zeros(NUM_TASKS, dtype=np.float32)
    one_hot[task] = 1.0
    obs: dict[str, Any] = {
        "observation.state": state.astype(np.float32),
        "observation.environment_state": np.concatenate([*objects, one_hot]).astype(np.float32),
        "task": language,
        "task_index": task,
    }
    if camera:
        obs[LOWDIM_IMAGE_KEYS[0]] = np.ascontiguousarray(raw["agentview_image"][::-1, ::-1])
        obs[LOWDIM_IMAGE_KEYS[1]] = np.ascontiguousarray(raw["robot0_eye_in_hand_image"][::-1, ::-1])
    return obs


def oft_observation(raw: Mapping[str, Any], language: str, task: int) -> dict[str, Any]:
    """The ``oft`` convention: OpenVLA-OFT's ``prepare_observation`` inputs before its resize to 224.

    ``state`` uses robosuite's ``quat2axisangle`` (OFT's ``libero_utils.quat2axisangle`` is a copy of it) on a
    copy of the quaternion (robosuite's clips its argument in place).
    """
    from robosuite.utils.transform_utils import quat2axisangle

    quat = np.array(raw["robot0_eef_quat"], dtype=np.float64)
    state = np.concatenate((raw["robot0_eef_pos"], quat2axisangle(quat), raw["robot0_gripper_qpos"]))
    return {
        "full_image": np.ascontiguousarray(raw["agentview_image"][::-1, ::-1]),
        "wrist_image": np.ascontiguousarray(raw["robot0_eye_in_hand_image"][::-1, ::-1]),
        "state": state,
        "task": language,
        "task_index": task,
    }


class LeRobotObservation:
    """The ``lerobot`` convention: LeRobot 0.7's own LIBERO observation path applied to the harness's raw obs.

    Holds a LeRobot ``lerobot.sim.integrations.libero.LiberoEnv`` built without init states (its constructor then
    touches no simulator and no init-state file) whose simulator slot is the harness's LIBERO ``ControlEnv``, so
    ``_format_raw_obs`` reads the same controller (``ee_ori_mat``) LeRobot's env would. Each call then runs, in
    ``lerobot-eval``'s order: the integration's ``canonical_observation`` (what ``LocalVectorEnv`` applies to every
    env's observation), the batch of one (``LocalVectorEnv``'s ``np.stack`` per key),
    ``prepare_canonical_observation`` (``rollout``'s conversion for envs whose ``metadata`` says
    ``canonical_observations``), ``task`` = [instruction], and the LIBERO env preprocessor of
    ``LiberoEnvConfig.get_env_processors``.

    Against LeRobot 0.6.1 (``LiberoProcessorStep`` after ``preprocess_observation``) the keys, shapes, dtypes,
    images, eef position and gripper values are bit-identical; the axis-angle ``state[:, 3:6]`` differs by one or two
    float32 ulps on most steps (0.7 computes ``quat[:3] · (2·arccos(w) / √(1 − w²))`` in NumPy, 0.6.1
    ``(quat[:3] / √(1 − w²)) · 2·acos(w)`` in torch), so episodes recorded under 0.6.1 do not replay bit for bit.

    Args:
        task: LIBERO-Spatial task index.
        control_env: the harness's ``ControlEnv`` (cameras on, ``image_size`` px).
        image_size: its camera height = width, pixels.
        objects: append the five objects' world positions to the state (the ``lerobot_objects`` convention).
    """

    def __init__(self, task: int, control_env: Any, image_size: int, objects: bool = False) -> None:
        suite = _suite()  # writes LIBERO's path config before LeRobot's integration imports libero
        from lerobot.envs.configs import LiberoEnvConfig
        from lerobot.sim.integrations.libero import LiberoEnv, canonical_observation

        self._env = LiberoEnv(
            task_suite=suite,
            task_id=task,
            task_suite_name=LIBERO_SUITE,
            obs_type="pixels_agent_pos",
            observation_width=image_size,
            observation_height=image_size,
            init_states=False,
        )
        self._env._env = control_env  # noqa: SLF001 - the simulator LeRobot's env would own
        self._canonical = canonical_observation
        config = LiberoEnvConfig(task=LIBERO_SUITE, observation_height=image_size, observation_width=image_size)
        self._processor, _ = config.get_env_processors()
        self.task_description = str(self._env.task_description)
        self.objects = bool(objects)

    def __call__(self, raw: Mapping[str, Any]) -> dict[str, Any]:
        """The batch LeRobot's eval loop hands the policy preprocessor for raw LIBERO observation ``raw``."""
        from lerobot.envs.utils import prepare_canonical_observation

        formatted = self._env._format_raw_obs(dict(raw))  # noqa: SLF001 - LeRobot's own formatting
        canonical = self._canonical(formatted)
        batched = {key: np.stack([value]) for key, value in canonical.items()}
        obs: dict[str, Any] = prepare_canonical_observation(batched)
        obs["task"] = [self.task_description]
        out: dict[str, Any] = self._processor(obs)
        if self.objects:
            import torch

            state = out["observation.state"]
            positions = np.concatenate([raw[f"{name}_pos"] for name in OBJECT_NAMES]).astype(np.float32)
            extra = torch.as_tensor(positions, dtype=state.dtype, device=state.device).reshape(1, -1)
            out["observation.state"] = torch.cat([state, extra], dim=1)
        return out

    def detach(self) -> None:
        """Drop the reference to the simulator (LeRobot's env must never close the harness's)."""
        self._env._env = None  # noqa: SLF001
