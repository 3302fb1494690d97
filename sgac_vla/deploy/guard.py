"""Bounded decoding in front of LeRobot 0.7's policy server: codec limits derived from the served deployment, applied
by a transport wrapper before LeRobot's own decode sees a message.

LeRobot's ``PolicyServer`` decodes every inbound message with its codec's module defaults (``CodecLimits()``:
32 MiB payload, 64 MiB decoded, 4096² pixels per image) whatever the deployment serves. A JPEG record of a few
hundred bytes whose header declares 4096 × 4096 pixels passes those limits and decodes to a 48 MiB array (about
100 MB traced by ``tracemalloc``, plus Pillow's own 64 MiB buffer), in any message type, from any peer that can
query the unauthenticated ``describe`` endpoint. The server takes its transport in its constructor
(``PolicyServer(worker, transport)``): that is the seam used here; no LeRobot module or function is patched.

**Limits** (:func:`deployment_limits`): from the deployment's :class:`~lerobot.inference.PolicyCapabilities`
(its observation features, action feature, chunk length P) and the server's ``--language.max_input_chars`` C, with
a headroom h (``--guard.headroom``, default :data:`DEFAULT_HEADROOM`) on every byte bound (:class:`DeclaredSizes`
lists the needs):

* ``max_image_pixels`` = the largest declared RGB feature's H·W, exactly (a JPEG header must match its declared
  shape, and the worker refuses any shape but the declared one);
* ``max_tensor_bytes`` = h × the largest declared tensor (an observation tensor, or a P × action-dim
  continuation);
* ``max_decoded_bytes`` = h × D, D = the sum of every declared feature's bytes (RGB: H·W·3) and both
  continuations: what one legitimate observation decodes to;
* ``max_payload_bytes`` = h × (each feature's raw bytes, + :data:`JPEG_HEADER_BYTES` per image, + both
  continuations, + the task text (and a language query's text: 4·C bytes each, UTF-8's worst case),
  + the declared names and :data:`NODE_BYTES` per structural node);
* ``max_string_bytes`` = max(4·C, 4 × the longest declared name, 256);
* ``max_nodes`` / ``max_container_items`` / ``max_rank`` / ``max_dimension`` / ``max_depth``: the structure of
  the largest admission message (``open`` lists every feature spec) × h, the declared ranks and dimensions, and
  :data:`MAX_DEPTH`;
* every bound is capped at LeRobot's default: the guard never admits what LeRobot's own decode refuses.

**Guard** (:class:`GuardedTransport`): forwards every call to the real transport; the subscribers and queryables
it declares are wrapped so that each inbound payload p, before the server's pump sees it, is

1. refused unread when it is not bytes or ``len(p) > max_payload_bytes`` (reason ``payload_bytes``): no parse;
2. refused (reason ``header``) when its envelope's ``version`` is not the integer 1 or its ``message_type`` not
   one of LeRobot's message types, read by a streaming MessagePack pass that looks at each top-level value's type
   byte and skips, without building, everything else (LeRobot's ``Envelope`` would put the offending value's
   ``repr`` into its error message, measured at over 20 × the bytes of the value);
3. decoded with ``decode_message(p, limits)`` and the result discarded; a ``ProtocolError`` or any other
   exception refuses it with a reason from a fixed vocabulary (:data:`REASONS`);
4. otherwise handed on as the same bytes object, unchanged.

A refused subscriber message is dropped; a refused query is answered with LeRobot's ``MALFORMED`` error envelope
when it passed steps 1–2 and its header parses within the limits (``peek_envelope``: the reply carries the query's
own correlation ids and the refusal reason, nothing of its body), else dropped. Every refusal is counted per reason
(:attr:`GuardedTransport.stats`) and logged with the reason, the channel key and the payload length, never the
payload's contents (the first :data:`LOG_FIRST` per reason, then every :data:`LOG_EVERY`-th).

**Invariants.** (1) Every payload the server's pumps decode has already decoded within the deployment's limits,
and LeRobot's decode is deterministic and its defaults are no tighter, so the server's own decode of it allocates
no more. (2) Peak traced memory of the guard's decode of a message of n bytes is at most ``k × (n + D)``
(``tests/test_deploy_guard.py`` states k = 20 for its deployment and fuzzes it); a refused query's error reply
adds MessagePack's fixed 256 KiB packer buffer, as every reply LeRobot encodes does; Pillow's pixel buffer
(4 bytes per pixel, outside ``tracemalloc``) is at most ``4 × max_image_pixels`` per image. (3) Time: a payload
over the byte bound is refused before any parse; a passed payload is decoded twice (guard, then server), each
linear in its bytes apart from the JPEG decoder's work, which the byte and pixel bounds limit.

No ``from __future__ import annotations``: draccus parses :class:`GuardFlags` inside the server's config and needs
its annotations as objects.
"""

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, ClassVar

import msgpack
import numpy as np
from lerobot.inference import DEFAULT_MAX_TEXT_INPUT_CHARS, FeatureSpec, PolicyCapabilities
from lerobot.transport import (
    BoundedQueryable,
    BoundedSubscriber,
    CodecLimits,
    ErrorCode,
    MessageType,
    PendingQuery,
    ProtocolError,
    ZenohTransport,
    decode_message,
    encode_message,
)
from lerobot.transport.protocol import peek_envelope

__all__ = [
    "DEFAULT_HEADROOM",
    "LIMIT_CHOICES",
    "REASONS",
    "DeclaredSizes",
    "DecodeGuard",
    "GuardFlags",
    "GuardedQueryable",
    "GuardedSubscriber",
    "GuardedTransport",
    "declared_sizes",
    "deployment_limits",
]

logger = logging.getLogger(__name__)

DEFAULT_HEADROOM = 2.0
"""h: every byte bound is the deployment's need × h (``--guard.headroom`` widens it)."""

LIMIT_CHOICES: tuple[str, ...] = ("deployment", "lerobot")
"""``--guard.limits``: bounds derived from the served deployment (default), or LeRobot's module defaults."""

JPEG_HEADER_BYTES = 1024
"""Per-image payload allowance beyond its raw H·W·3 bytes: a JPEG's markers, quantisation and Huffman tables
(Pillow's JPEG of noise at quality 100 stays below 0.9 × the raw bytes from 32 × 32 up)."""

NODE_BYTES = 64
"""Payload allowance per structural node (a key, its MessagePack header and a short scalar value)."""

ENVELOPE_NODES = 64
"""Structural nodes of an envelope and the scalar fields of its largest body, beyond the declared features."""

MAX_DEPTH = 8
"""Nesting bound (the deepest legitimate value, a feature spec's name list in ``open``, sits at depth 4)."""

MIN_STRING_BYTES = 256
"""Floor of ``max_string_bytes``: ids, the artifact identity, mode and encoding names."""

LOG_FIRST = 10
LOG_EVERY = 1000
"""Refusals logged per reason: the first :data:`LOG_FIRST`, then every :data:`LOG_EVERY`-th (a flood of hostile
messages must not become a flood of log lines)."""

REASONS: tuple[str, ...] = (
    "payload_bytes",
    "header",
    "image_pixels",
    "tensor_bytes",
    "decoded_bytes",
    "shape",
    "structure",
    "jpeg",
    "msgpack",
    "malformed",
    "decode_error",
)
"""Why a payload was refused: over the byte bound or not bytes (before any parse); an envelope version or message
type that is not LeRobot's (before LeRobot's decode); an image over the pixel bound;
a tensor over the tensor bound; a message over the decoded bound; a tensor rank or dimension out of bounds; too
many nodes, items or levels; a JPEG that does not decode to its declared shape; MessagePack the bounded parser
refuses (a string or container over its bound among them); another ``ProtocolError``; any other decode error."""

_CODEC_REASONS: tuple[tuple[str, str], ...] = (
    ("pixel limit", "image_pixels"),
    ("Tensor exceeds decoded byte limit", "tensor_bytes"),
    ("decoded tensor/image bytes", "decoded_bytes"),
    ("tensor rank", "shape"),
    ("tensor dimensions", "shape"),
    ("node count", "structure"),
    ("Encoded message exceeds byte limit", "payload_bytes"),
    ("JPEG", "jpeg"),
    ("MessagePack", "msgpack"),
)
"""A fragment of LeRobot's codec message → the reason it is counted under. The message only selects the reason;
it is never logged or sent (some ``ProtocolError`` s quote the offending value)."""


# =========================================================================================================== limits
@dataclass(frozen=True)
class DeclaredSizes:
    """What the deployment's largest legitimate inbound messages need, before headroom.

    Attributes:
        tensor_bytes: the largest declared tensor, bytes (an observation tensor or a P × action-dim continuation).
        image_pixels: the largest declared RGB feature's H·W (1 without images).
        decoded_bytes: D, bytes one observation decodes to: every feature (RGB: H·W·3) and both continuations.
        payload_bytes: bytes of the largest legitimate message: raw features + a JPEG header per image, both
            continuations, the texts (4 bytes per character), the declared names and the structure.
        string_bytes: the longest legitimate string, UTF-8 bytes.
        nodes: structural nodes of the largest message (``open``: every feature spec).
        items: the largest container's length.
        rank: the largest declared tensor rank (continuations are rank 2).
        dimension: the largest declared tensor dimension.
    """

    tensor_bytes: int
    image_pixels: int
    decoded_bytes: int
    payload_bytes: int
    string_bytes: int
    nodes: int
    items: int
    rank: int
    dimension: int


def _feature_bytes(feature: FeatureSpec) -> int:
    return math.prod(feature.shape) * np.dtype(feature.dtype).itemsize


def _utf8(texts: Iterable[str]) -> list[int]:
    return [len(text.encode("utf-8")) for text in texts]


def declared_sizes(
    capabilities: PolicyCapabilities, *, max_input_chars: int = DEFAULT_MAX_TEXT_INPUT_CHARS
) -> DeclaredSizes:
    """The needs of a deployment's inbound messages (:class:`DeclaredSizes`), from its declared features.

    Args:
        capabilities: the served deployment's contract (``runner.capabilities``): observation features, the
            action feature, ``prediction_steps`` P, ``model_action_dim``, ``language``.
        max_input_chars: C, the server's ``--language.max_input_chars`` (the task and a query's text, characters).

    Raises:
        ValueError: ``max_input_chars`` is not a positive int.
    """
    if isinstance(max_input_chars, bool) or not isinstance(max_input_chars, int) or max_input_chars < 1:
        raise ValueError(f"max_input_chars (--language.max_input_chars) must be an int >= 1, got {max_input_chars!r}")
    action = capabilities.action_feature
    itemsize = np.dtype(action.dtype).itemsize
    steps = capabilities.prediction_steps
    widths = (capabilities.model_action_dim or action.shape[0], action.shape[0])  # model, canonical continuation
    continuations = [steps * width * itemsize for width in widths]
    images = [f for f in capabilities.features if f.kind == "rgb"]
    tensors = [f for f in capabilities.features if f.kind != "rgb"]
    specs = (*capabilities.features, action)
    names = [s for f in specs for s in (f.name, f.semantics, f.dtype, f.kind, *f.names)]
    text = 4 * max_input_chars
    nodes = ENVELOPE_NODES + sum(8 + len(f.shape) + len(f.names) for f in specs) + 2 * (7 + 2)
    raw = sum(_feature_bytes(f) for f in capabilities.features)
    return DeclaredSizes(
        tensor_bytes=max([*(_feature_bytes(f) for f in tensors), *continuations]),
        image_pixels=max([1, *(f.shape[0] * f.shape[1] for f in images)]),
        decoded_bytes=raw + sum(continuations),
        payload_bytes=raw
        + JPEG_HEADER_BYTES * len(images)
        + sum(continuations)
        + text * (2 if capabilities.language else 1)
        + sum(_utf8(names))
        + NODE_BYTES * nodes,
        string_bytes=max([text, MIN_STRING_BYTES, *(4 * n for n in _utf8(names))]),
        nodes=nodes,
        items=max([16, len(capabilities.features), *(len(f.names) for f in specs)]),
        rank=max([2, *(len(f.shape) for f in specs)]),
        dimension=max([steps, *widths, *(d for f in specs for d in f.shape)]),
    )


def _check_headroom(headroom: float, flag: str = "headroom") -> float:
    if isinstance(headroom, bool) or not isinstance(headroom, (int, float)) or not math.isfinite(headroom):
        raise ValueError(f"{flag} must be a finite number >= 1, got {headroom!r}")
    if headroom < 1:
        raise ValueError(f"{flag} must be >= 1 (it multiplies the deployment's byte bounds), got {headroom!r}")
    return float(headroom)


def deployment_limits(
    capabilities: PolicyCapabilities,
    *,
    max_input_chars: int = DEFAULT_MAX_TEXT_INPUT_CHARS,
    headroom: float = DEFAULT_HEADROOM,
) -> CodecLimits:
    """LeRobot codec limits that admit exactly what the deployment's inbound messages need (the module docstring).

    Args:
        capabilities: the served deployment's contract (``runner.capabilities``).
        max_input_chars: C, the server's ``--language.max_input_chars``.
        headroom: h ≥ 1, the multiple of every byte and structure bound (pixels, rank and dimensions are exact).

    Returns:
        ``CodecLimits`` with each field at most LeRobot's default.

    Raises:
        ValueError: ``headroom`` < 1 or not finite, ``max_input_chars`` not a positive int.
    """
    h = _check_headroom(headroom)
    need = declared_sizes(capabilities, max_input_chars=max_input_chars)
    default = CodecLimits()

    def scaled(value: int) -> int:
        return math.ceil(h * value)

    derived = {
        "max_payload_bytes": scaled(need.payload_bytes),
        "max_decoded_bytes": scaled(need.decoded_bytes),
        "max_tensor_bytes": scaled(need.tensor_bytes),
        "max_image_pixels": need.image_pixels,
        "max_dimension": need.dimension,
        "max_rank": need.rank,
        "max_string_bytes": need.string_bytes,
        "max_container_items": scaled(need.items),
        "max_nodes": scaled(need.nodes),
        "max_depth": MAX_DEPTH,
    }
    return CodecLimits(**{name: min(value, getattr(default, name)) for name, value in derived.items()})


# ============================================================================================================ guard
def _reason(exc: BaseException) -> str:
    if not isinstance(exc, ProtocolError):
        return "decode_error"
    text = str(exc)
    return next((reason for fragment, reason in _CODEC_REASONS if fragment in text), "malformed")


_ENVELOPE_VERSION = 1
_MESSAGE_TYPES = frozenset(str(kind) for kind in MessageType)


def _is_int(type_byte: int) -> bool:  # MessagePack's fixint, uint 8–64, int 8–64, negative fixint
    return type_byte <= 0x7F or 0xCC <= type_byte <= 0xD3 or type_byte >= 0xE0


def _is_str(type_byte: int) -> bool:  # fixstr, str 8–32
    return 0xA0 <= type_byte <= 0xBF or 0xD9 <= type_byte <= 0xDB


def _header_refusal(payload: bytes, limits: CodecLimits) -> str | None:
    """``"header"`` when the top-level map's ``version`` is not the integer 1 or its ``message_type`` not one of
    LeRobot's message types; ``"msgpack"`` when the stream breaks; ``None`` otherwise (a payload that is no map, or
    lacks those keys, is left to LeRobot's decode, which refuses it with a fixed message).

    One streaming pass within ``limits``: a key is read (a string), a ``version`` / ``message_type`` value is read
    only after its type byte says it is an integer / a string, every other value is skipped unbuilt.
    """
    unpacker = msgpack.Unpacker(
        raw=False,
        max_buffer_size=max(1, len(payload)),
        max_str_len=limits.max_string_bytes,
        max_bin_len=limits.max_payload_bytes,
        max_array_len=limits.max_container_items,
        max_map_len=limits.max_container_items,
        max_ext_len=0,
    )
    unpacker.feed(payload)
    try:
        entries = unpacker.read_map_header()
    except Exception:
        return None  # not a map: LeRobot's decode refuses it
    try:
        for _ in range(entries):
            if not _is_str(payload[unpacker.tell()]):
                return None  # a non-string key: LeRobot's parser refuses it
            key = unpacker.unpack()
            kind = payload[unpacker.tell()]
            if key == "version":
                if not _is_int(kind) or unpacker.unpack() != _ENVELOPE_VERSION:
                    return "header"
            elif key == "message_type":
                if not _is_str(kind) or unpacker.unpack() not in _MESSAGE_TYPES:
                    return "header"
            else:
                unpacker.skip()
    except Exception:
        return "msgpack"
    return None


class DecodeGuard:
    """The bounded decode of inbound payloads, its counters and its log (module docstring, steps 1–3).

    Args:
        limits: the codec limits every payload must decode within.

    Attributes:
        limits: those limits.
    """

    def __init__(self, limits: CodecLimits) -> None:
        self.limits = limits
        self._lock = threading.Lock()
        self._refused: Counter[str] = Counter()
        self._passed = 0

    def refusal(self, payload: Any) -> str | None:
        """Why ``payload`` must not reach the server (a :data:`REASONS` entry), or ``None`` to pass it.

        Over the byte bound (or not bytes) it is refused before any parse; then its envelope header is checked
        (``version``, ``message_type``) and it is decoded within the limits, the decoded message discarded.
        """
        if not isinstance(payload, bytes) or len(payload) > self.limits.max_payload_bytes:
            return "payload_bytes"
        try:
            header = _header_refusal(payload, self.limits)
            if header is not None:
                return header
            decode_message(payload, self.limits)
        except Exception as exc:  # any decode failure refuses: nothing the bounded decode rejects goes on
            return _reason(exc)
        return None

    def admit(self, payload: Any, channel: str) -> str | None:
        """:meth:`refusal`, counted, and logged without contents when refused; returns the refusal reason."""
        reason = self.refusal(payload)
        with self._lock:
            if reason is None:
                self._passed += 1
                return None
            self._refused[reason] += 1
            count = self._refused[reason]
        if count <= LOG_FIRST or count % LOG_EVERY == 0:
            size = len(payload) if isinstance(payload, bytes) else -1
            logger.warning(
                "Refused an inbound message on %s: reason=%s bytes=%d (decode limits: payload %d B, decoded %d B, "
                "image %d px); %d refused for this reason%s",
                channel,
                reason,
                size,
                self.limits.max_payload_bytes,
                self.limits.max_decoded_bytes,
                self.limits.max_image_pixels,
                count,
                f", further ones logged every {LOG_EVERY}th" if count == LOG_FIRST else "",
            )
        return reason

    def error_reply(self, payload: Any, reason: str) -> bytes | None:
        """LeRobot's ``MALFORMED`` error envelope answering a refused query, or ``None`` where it cannot be built
        safely: over the byte bound, a version or message type that is not LeRobot's (its ``repr`` would be
        formatted), or a header that does not parse within the limits."""
        if reason in ("payload_bytes", "header"):
            return None
        try:
            header = peek_envelope(payload, self.limits)
            return encode_message(
                header.error(ErrorCode.MALFORMED, f"Message refused by the server's decode limits ({reason})")
            )
        except Exception:
            return None

    @property
    def stats(self) -> dict[str, Any]:
        """``{"passed": int, "refused": {reason: int}}`` so far (a copy)."""
        with self._lock:
            return {"passed": self._passed, "refused": dict(self._refused)}


def _remaining(deadline: float | None) -> float | None:
    return None if deadline is None else max(0.0, deadline - time.monotonic())


class GuardedSubscriber:
    """A transport subscriber whose ``get`` returns only payloads the guard passes; refused ones are dropped.

    Args:
        inner: the real ``BoundedSubscriber[bytes]``.
        guard: the decode guard.
        channel: the key, for the log.

    Every other attribute (``dropped``, ``oversized``, ``close``...) is the inner subscriber's.
    """

    def __init__(self, inner: BoundedSubscriber[bytes], guard: DecodeGuard, channel: str) -> None:
        self.inner = inner
        self.guard = guard
        self.channel = channel

    def get(self, timeout: float | None = 0) -> bytes:
        """The oldest passed payload, unchanged; ``queue.Empty`` after ``timeout`` seconds (refused ones skipped).

        Args:
            timeout: seconds to wait in total, 0 polls, ``None`` waits indefinitely (as ``BoundedSubscriber``).
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            payload = self.inner.get(_remaining(deadline))
            if self.guard.admit(payload, self.channel) is None:
                return payload

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class GuardedQueryable:
    """A transport queryable whose ``get`` returns only queries whose payload the guard passes; a refused query is
    answered with a ``MALFORMED`` error envelope (:meth:`DecodeGuard.error_reply`) or dropped.

    Args:
        inner: the real ``BoundedQueryable``.
        guard: the decode guard.
        channel: the key, for the log.
    """

    def __init__(self, inner: BoundedQueryable, guard: DecodeGuard, channel: str) -> None:
        self.inner = inner
        self.guard = guard
        self.channel = channel

    def get(self, timeout: float | None = 0) -> PendingQuery:
        """The next live query whose payload passed, unchanged; ``queue.Empty`` after ``timeout`` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            query = self.inner.get(_remaining(deadline))
            reason = self.guard.admit(query.payload, self.channel)
            if reason is None:
                return query
            reply = self.guard.error_reply(query.payload, reason)
            try:
                if reply is not None:
                    query.reply(reply)
            except Exception:  # the refusal stands; a failed error reply must not stop the server's pump
                logger.warning("The error reply to a refused query on %s could not be sent", self.channel)
            finally:
                query.drop()  # releases the handle; harmless after a reply

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class GuardedTransport:
    """A LeRobot transport (``ZenohTransport``) whose declared subscribers and queryables pass only payloads that
    decode within ``limits``; every other call is the real transport's (the module docstring).

    Args:
        transport: the real transport (not yet opened; the server opens and closes it through this wrapper).
        limits: the decode limits (:func:`deployment_limits`).

    Attributes:
        transport: the real transport.
        guard: the decode guard (its :attr:`~DecodeGuard.stats`).
    """

    def __init__(self, transport: ZenohTransport, limits: CodecLimits) -> None:
        self.transport = transport
        self.guard = DecodeGuard(limits)

    @property
    def limits(self) -> CodecLimits:
        """The decode limits."""
        return self.guard.limits

    @property
    def stats(self) -> dict[str, Any]:
        """Payloads passed and refused per reason (:attr:`DecodeGuard.stats`)."""
        return self.guard.stats

    def subscribe(self, key: str, capacity: int = 2) -> GuardedSubscriber:
        """The real transport's subscriber on ``key``, guarded."""
        return GuardedSubscriber(self.transport.subscribe(key, capacity=capacity), self.guard, key)

    def declare_queryable(self, key: str, capacity: int = 8, reply_timeout: float = 30.0) -> GuardedQueryable:
        """The real transport's queryable on ``key``, guarded."""
        inner = self.transport.declare_queryable(key, capacity=capacity, reply_timeout=reply_timeout)
        return GuardedQueryable(inner, self.guard, key)

    def close(self) -> None:
        """Close the real transport, logging what the guard passed and refused."""
        stats = self.stats
        logger.info("Inbound decode guard: %d messages passed, refused %s", stats["passed"], stats["refused"] or "none")
        self.transport.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.transport, name)

    def __enter__(self) -> "GuardedTransport":
        self.transport.open()
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()


# ============================================================================================================ flags
@dataclass
class GuardFlags:
    """``--guard.limits`` and ``--guard.headroom`` of ``sgac-policy-server``.

    Attributes:
        limits: ``"deployment"`` (default): every inbound message is decoded first within limits derived from the
            served deployment (:func:`deployment_limits`); ``"lerobot"``: no guard, LeRobot's module defaults
            (``CodecLimits()``: 32 MiB payload, 64 MiB decoded, 4096² pixels) are all that bound a message.
        headroom: h ≥ 1, the multiple of the deployment's byte and structure bounds (default 2); widen it only
            for a client whose messages the guard refuses with reason ``payload_bytes`` / ``decoded_bytes`` /
            ``structure``.

    Raises:
        ValueError: a bad value, named (``--guard.headroom must be >= 1 ...``).
    """

    flag_prefix: ClassVar[str] = "--guard."

    limits: str = "deployment"
    headroom: float = DEFAULT_HEADROOM

    def __post_init__(self) -> None:
        p = self.flag_prefix
        if self.limits not in LIMIT_CHOICES:
            raise ValueError(
                f"{p}limits must be 'deployment' (bounds derived from the served features) or 'lerobot' (LeRobot's "
                f"module defaults), got {self.limits!r}"
            )
        _check_headroom(self.headroom, f"{p}headroom")
        if self.limits == "lerobot" and self.headroom != DEFAULT_HEADROOM:
            raise ValueError(
                f"{p}headroom={self.headroom!r} widens the deployment's limits; {p}limits=lerobot uses LeRobot's "
                "defaults instead: drop one of the two"
            )

    def codec_limits(
        self, capabilities: PolicyCapabilities, *, max_input_chars: int = DEFAULT_MAX_TEXT_INPUT_CHARS
    ) -> CodecLimits | None:
        """The guard's limits for this deployment, ``None`` for ``--guard.limits=lerobot``."""
        if self.limits == "lerobot":
            return None
        return deployment_limits(capabilities, max_input_chars=max_input_chars, headroom=self.headroom)

    def transport(
        self,
        transport: ZenohTransport,
        capabilities: PolicyCapabilities,
        *,
        max_input_chars: int = DEFAULT_MAX_TEXT_INPUT_CHARS,
    ) -> ZenohTransport | GuardedTransport:
        """``transport`` guarded with this deployment's limits (logged), or as it is for ``--guard.limits=lerobot``
        (with a warning)."""
        limits = self.codec_limits(capabilities, max_input_chars=max_input_chars)
        if limits is None:
            logger.warning(
                "%slimits=lerobot: inbound messages are decoded with LeRobot's defaults only (%s)",
                self.flag_prefix,
                CodecLimits(),
            )
            return transport
        logger.info("Inbound decode limits (%slimits=deployment, headroom %g): %s", self.flag_prefix,
                    self.headroom, limits)
        return GuardedTransport(transport, limits)
