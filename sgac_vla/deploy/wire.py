"""A safe codec for LeRobot's async-inference messages: an allow-list unpickler, message checks and size limits.

LeRobot 0.6.1's ``policy_server`` / ``robot_client`` exchange *pickled* Python objects over gRPC:

==========================  ========================  =================================================
message                     direction                 object
==========================  ========================  =================================================
``SendPolicyInstructions``  client → server           ``RemotePolicyConfig``
``SendObservations``        client → server (stream)  ``TimedObservation`` (robot readings, camera images)
``GetActions``              server → client           ``list[TimedAction]`` (one chunk, torch tensors)
==========================  ========================  =================================================

``pickle.loads`` of bytes from the network runs whatever the sender chose (``__reduce__`` may return
``(os.system, ("...",))``), so a client could run code on the policy server and a server on the robot computer.
:func:`decode` never does: :class:`SafeUnpickler` resolves only the globals the protocol carries
(:data:`ALLOWED_GLOBALS`: LeRobot's three message classes and ``PolicyFeature`` / ``FeatureType``, numpy's and
torch's array/tensor reconstruction helpers, ``torch.Size`` / ``torch.device`` / torch dtypes and a few plain
builtins); anything else — ``os.system``, ``builtins.eval``, ``open``, ``getattr``, a class of another module —
stops the decoding at that opcode, before anything is called. Tensor storages are rebuilt with
``torch.load(..., weights_only=True)`` (PyTorch's restricted loader) instead of the ``weights_only=False`` load
that ``torch.storage._load_from_bytes`` does, and a numpy reconstruction may not allocate more than the message.
The decoded object is then checked field by field (:func:`check_message`): the expected class, exactly its
dataclass fields (no extra attributes), and the field types (``timestep`` an int, ``action`` a finite-size
tensor, observation values arrays / tensors / numbers / strings, ...). Every message is refused above a size
limit (:data:`DEFAULT_MAX_MESSAGE_BYTES`) before it is decoded.

A refusal raises :class:`WireError` with the gRPC status it maps to (``INVALID_ARGUMENT`` for a bad payload,
``RESOURCE_EXHAUSTED`` for an oversize one); the server aborts that call with it and keeps serving.
:func:`encode` is ``pickle.dumps`` (what LeRobot's peers decode), after the same check of the outgoing object.
"""

from __future__ import annotations

import dataclasses
import io
import math
import numbers
import pickle
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

__all__ = [
    "ALLOWED_GLOBALS",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "MessageTooLarge",
    "RefusedMessage",
    "SafeUnpickler",
    "WireError",
    "check_message",
    "decode",
    "encode",
]

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
"""64 MiB: the largest message decoded by default (an observation with several 1080p camera frames fits)."""


class WireError(ValueError):
    """A message was refused; nothing in it ran.

    Attributes:
        status: the ``grpc.StatusCode`` name the refusal maps to (``"INVALID_ARGUMENT"``, ...).
    """

    status = "INVALID_ARGUMENT"


class RefusedMessage(WireError):
    """A payload that is not one of the protocol's messages (a forbidden global, a wrong type, a torn pickle)."""

    status = "INVALID_ARGUMENT"


class MessageTooLarge(WireError):
    """A message above the size limit (refused before decoding)."""

    status = "RESOURCE_EXHAUSTED"


# ---------------------------------------------------------------------------------------------- reconstruction
def _safe_storage_from_bytes(data: bytes) -> Any:
    """``torch.storage._load_from_bytes`` with PyTorch's restricted loader (no code runs), onto the CPU."""
    if not isinstance(data, (bytes, bytearray)):
        raise pickle.UnpicklingError("a tensor storage must be bytes")
    return torch.load(io.BytesIO(bytes(data)), weights_only=True, map_location="cpu")


def _rebuild_tensor_v2(storage: Any, *args: Any, **kwargs: Any) -> torch.Tensor:
    """``torch._utils._rebuild_tensor_v2`` for a plain storage and no backward hooks."""
    from torch._utils import _rebuild_tensor_v2

    if not isinstance(storage, (torch.TypedStorage, torch.UntypedStorage)):
        raise pickle.UnpicklingError(f"a tensor needs a storage, got {type(storage).__name__}")
    hooks = args[4] if len(args) > 4 else kwargs.get("backward_hooks")
    if hooks:
        raise pickle.UnpicklingError("tensors with backward hooks are not part of the protocol")
    return _rebuild_tensor_v2(storage, *args, **kwargs)


class _NDArrayToken:
    """What a message's ``numpy.ndarray`` global resolves to: a name for ``_reconstruct``, not the class itself (so
    a message cannot call ``ndarray(shape)`` and allocate without bound)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise pickle.UnpicklingError("numpy arrays are rebuilt by numpy's _reconstruct only")


def _bounded(limit: int) -> Callable[..., Any]:
    """numpy's ``_reconstruct(subtype, shape, dtype)`` for a plain ``ndarray`` of at most ``limit`` elements
    (numpy's own pickles always reconstruct an empty array and fill it from the message)."""
    from numpy._core.multiarray import _reconstruct

    def reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
        if subtype is not _NDArrayToken:
            raise pickle.UnpicklingError("only plain numpy arrays are part of the protocol")
        dims = (shape,) if isinstance(shape, int) else tuple(shape)
        if not all(isinstance(d, int) and d >= 0 for d in dims) or math.prod(dims) > limit:
            raise pickle.UnpicklingError(f"numpy array of shape {shape!r} exceeds the message")
        return _reconstruct(np.ndarray, shape, dtype)

    return reconstruct


def _latin1(text: Any, encoding: Any = "latin1") -> bytes:
    """``_codecs.encode(text, "latin1")``: how pickle protocol 2 spells ``bytes``; no other codec."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode is part of the protocol for latin1 text only")
    return text.encode("latin1")


def _bytearray(data: Any = b"") -> bytearray:
    """``bytearray`` of bytes only (``bytearray(10**10)`` would allocate 10 GB)."""
    if not isinstance(data, (bytes, bytearray)):
        raise pickle.UnpicklingError("a bytearray must be built from bytes")
    return bytearray(data)


def _numpy_scalar(dtype: Any, *args: Any) -> Any:
    from numpy._core.multiarray import scalar

    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise pickle.UnpicklingError("only numeric numpy scalars are part of the protocol")
    return scalar(dtype, *args)


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
    from numpy._core.numeric import _frombuffer

    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise pickle.UnpicklingError("only numeric numpy arrays are part of the protocol")
    return _frombuffer(buf, dtype, shape, order)


def _message_classes() -> dict[tuple[str, str], Any]:
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
    from lerobot.configs.types import FeatureType, PolicyFeature

    return {
        (cls.__module__, cls.__qualname__): cls
        for cls in (RemotePolicyConfig, TimedAction, TimedObservation, PolicyFeature, FeatureType)
    }


ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {
        ("lerobot.async_inference.helpers", "RemotePolicyConfig"),
        ("lerobot.async_inference.helpers", "TimedAction"),
        ("lerobot.async_inference.helpers", "TimedObservation"),
        ("lerobot.configs.types", "PolicyFeature"),
        ("lerobot.configs.types", "FeatureType"),
        ("torch._utils", "_rebuild_tensor_v2"),
        ("torch.storage", "_load_from_bytes"),
        ("torch", "Size"),
        ("torch", "device"),
        ("collections", "OrderedDict"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy.core.multiarray", "_reconstruct"),  # pickles from numpy < 2
        ("numpy.core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("builtins", "bytearray"),
        ("builtins", "complex"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "slice"),
        ("_codecs", "encode"),  # protocol 2's bytes (latin1 only)
    }
)
"""``(module, name)`` of every global a message may reference, plus torch's dtypes (``torch.float32``, ...).
Helpers that could run code or allocate without bound are replaced by checked versions."""

_TORCH_DTYPES = {name for name in dir(torch) if isinstance(getattr(torch, name, None), torch.dtype)}


class SafeUnpickler(pickle.Unpickler):
    """A ``pickle.Unpickler`` that resolves only :data:`ALLOWED_GLOBALS` (and torch dtypes).

    Args:
        file: a binary stream holding one pickle.
        limit: the message size in bytes; a numpy reconstruction may not allocate more.
    """

    def __init__(self, file: io.BufferedIOBase | io.BytesIO, limit: int = DEFAULT_MAX_MESSAGE_BYTES) -> None:
        super().__init__(file)
        self._limit = limit

    def find_class(self, module: str, name: str) -> Any:
        key = (module, name)
        if module == "torch" and name in _TORCH_DTYPES:
            return getattr(torch, name)
        if key not in ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(f"{module}.{name} is not a type the async-inference protocol carries")
        if name == "_load_from_bytes":
            return _safe_storage_from_bytes
        if name == "_rebuild_tensor_v2":
            return _rebuild_tensor_v2
        if name == "_reconstruct":
            return _bounded(self._limit)
        if name == "scalar":
            return _numpy_scalar
        if name == "_frombuffer":
            return _frombuffer
        if key == ("numpy", "ndarray"):
            return _NDArrayToken
        if key == ("builtins", "bytearray"):
            return _bytearray
        if key == ("_codecs", "encode"):
            return _latin1
        classes = _message_classes()
        if key in classes:
            return classes[key]
        return super().find_class(module, name)

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError("persistent ids are not part of the async-inference protocol")


# ---------------------------------------------------------------------------------------------- checks
def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_real(v: Any) -> bool:
    return isinstance(v, (numbers.Real, np.number)) and not isinstance(v, (bool, np.bool_))


def _observation_value(v: Any) -> bool:
    if isinstance(v, (np.ndarray, torch.Tensor)):
        return v.dtype != np.dtype(object) if isinstance(v, np.ndarray) else True
    return isinstance(v, (str, bool, np.bool_)) or _is_real(v)


def _fields(obj: Any, cls: type, what: str) -> dict[str, Any]:
    """``obj``'s attributes, which must be exactly ``cls``'s dataclass fields."""
    if type(obj) is not cls:
        raise RefusedMessage(f"{what} must be a {cls.__name__}, got {type(obj).__name__}")
    state = getattr(obj, "__dict__", {})
    names = {f.name for f in dataclasses.fields(cls)}
    extra, missing = sorted(set(state) - names), sorted(names - set(state))
    if extra or missing:
        detail = f"unexpected fields {extra}" if extra else f"missing fields {missing}"
        raise RefusedMessage(f"{what} ({cls.__name__}) has {detail}")
    return state


def _require(ok: bool, what: str, field: str, value: Any, must: str) -> None:
    if not ok:
        text = repr(value) if not isinstance(value, (np.ndarray, torch.Tensor)) else type(value).__name__
        raise RefusedMessage(f"{what}: {field} must be {must}, got {text[:80]}")


def _check_timed(state: Mapping[str, Any], what: str) -> None:
    ts, step = state["timestamp"], state["timestep"]
    _require(_is_real(ts) and math.isfinite(float(ts)), what, "timestamp", ts, "a finite number (s)")
    _require(_is_int(step), what, "timestep", step, "an integer")


def _check_policy_config(obj: Any) -> None:
    from lerobot.async_inference.helpers import RemotePolicyConfig
    from lerobot.configs.types import PolicyFeature

    what = "policy instructions"
    s = _fields(obj, RemotePolicyConfig, what)
    for name in ("policy_type", "pretrained_name_or_path", "device"):
        _require(isinstance(s[name], str) and bool(s[name]), what, name, s[name], "a non-empty string")
    chunk = s["actions_per_chunk"]
    _require(_is_int(chunk) and chunk >= 1, what, "actions_per_chunk", chunk, "an integer >= 1")
    rename = s["rename_map"]
    ok = isinstance(rename, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in rename.items())
    _require(ok, what, "rename_map", rename, "a mapping of strings to strings")
    features = s["lerobot_features"]
    _require(isinstance(features, dict) and all(isinstance(k, str) for k in features), what, "lerobot_features",
             features, "a mapping of feature names")
    for key, feature in features.items():
        _require(isinstance(feature, (dict, PolicyFeature)), what, f"lerobot_features[{key!r}]", feature,
                 "a feature description")


def _check_observation(obj: Any) -> None:
    from lerobot.async_inference.helpers import TimedObservation

    what = "observation"
    s = _fields(obj, TimedObservation, what)
    _check_timed(s, what)
    _require(isinstance(s["must_go"], bool), what, "must_go", s["must_go"], "true or false")
    observation = s["observation"]
    _require(isinstance(observation, dict), what, "observation", observation, "a mapping")
    for key, value in observation.items():
        _require(isinstance(key, str), what, "observation key", key, "a string")
        _require(_observation_value(value), what, f"observation[{key!r}]", value,
                 "an array, a tensor, a number or a string")


def _check_actions(obj: Any) -> None:
    from lerobot.async_inference.helpers import TimedAction

    what = "action chunk"
    _require(isinstance(obj, list), what, "the chunk", obj, "a list of TimedAction")
    for i, item in enumerate(obj):
        s = _fields(item, TimedAction, f"{what} item {i}")
        _check_timed(s, f"{what} item {i}")
        action = s["action"]
        ok = isinstance(action, torch.Tensor) and action.dtype.is_floating_point and action.ndim <= 2
        _require(ok, f"{what} item {i}", "action", action, "a floating-point tensor")


_CHECKS: dict[str, Callable[[Any], None]] = {
    "policy_config": _check_policy_config,
    "observation": _check_observation,
    "actions": _check_actions,
}
MessageKind = str
"""``"policy_config"`` (RemotePolicyConfig), ``"observation"`` (TimedObservation) or ``"actions"``
(list[TimedAction])."""


def check_message(obj: Any, kind: MessageKind) -> Any:
    """``obj`` when it is a well-formed message of ``kind`` (see :data:`MessageKind`); else :class:`RefusedMessage`
    naming the field."""
    if kind not in _CHECKS:
        raise ValueError(f"unknown message kind {kind!r}; expected one of {sorted(_CHECKS)}")
    _CHECKS[kind](obj)
    return obj


def decode(data: bytes, kind: MessageKind, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> Any:
    """The message of ``kind`` in ``data``, decoded with :class:`SafeUnpickler` and checked.

    Args:
        data: the pickled message (a gRPC message's ``data``, or a stream's reassembled bytes).
        kind: what the call carries (:data:`MessageKind`).
        max_bytes: size limit; larger messages are refused before decoding.

    Raises:
        MessageTooLarge: ``len(data) > max_bytes``.
        RefusedMessage: a forbidden global, a malformed pickle or a message of the wrong shape; nothing ran.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise RefusedMessage(f"a message must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise MessageTooLarge(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        obj = SafeUnpickler(io.BytesIO(bytes(data)), limit=max(len(data), 1) * 8).load()
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure to decode is the sender's: refuse, name it
        raise RefusedMessage(f"undecodable {kind.replace('_', ' ')}: {type(exc).__name__}: {exc}") from None
    return check_message(obj, kind)


def encode(obj: Any, kind: MessageKind) -> bytes:
    """``pickle.dumps(obj)`` after :func:`check_message` (what LeRobot's peers, and :func:`decode`, read)."""
    return pickle.dumps(check_message(obj, kind))
