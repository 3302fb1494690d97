"""sgac_vla.deploy.guard: inbound messages of ``sgac-policy-server`` decoded first within limits derived from the
served deployment.

* the limits follow the declared features (unit, no network);
* a bounded fuzz of the guard's decode: random bytes and mutated valid and hostile messages, each case's peak
  traced memory (``tracemalloc``) at most ``K × (message bytes + D)``, D the deployment's declared decoded bytes;
  LeRobot's default limits break that bound on a hostile message of 813 bytes (≈ 100 MB traced);
* a real guarded server on 127.0.0.1 (the tiny SmolVLA of ``tests/test_deploy_remote.py``, one server for the
  module) refuses and counts hostile messages of a few hundred bytes and still serves a normal client.
"""

from __future__ import annotations

import io
import random
import struct
import time
import tracemalloc
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any
from uuid import uuid4

import msgpack
import numpy as np
import pytest
from PIL import Image
from test_deploy_remote import (  # the tiny SmolVLA deployment, its server config and client
    DEPLOYMENT,
    FPS,
    SEMANTICS,
    H,
    _connect,
    _features,
    _free_port,
    _observation,
    _server_config,
    _serving,
    checkpoint,  # noqa: F401  (the module fixture: the tiny SmolVLA checkpoint)
)

K = 20
"""The stated multiple: the guard's decode of an n-byte message (and, for a refused query, its error reply) peaks
at ≤ K × (n + D) traced bytes, D = 3576 B the tiny deployment's declared decoded size. The largest term is Pillow's
fixed 64 KiB ``tobytes`` chunk when a JPEG decodes (≈ 15.8 × (n + D) for a 32 × 32 JPEG of ~800 bytes, the worst
case measured; under 1 × D for any image of 150 × 150 pixels or more); the rest are MessagePack objects (≤ 4 bytes
of ``str`` per UTF-8 byte, ≤ ~72 B per node, ≤ 246 nodes) and the decoded arrays with their copies (≤ 2 × the
decoded bound 2·D)."""

REPLY_BYTES = 320 * 1024
"""A refused query's error reply adds at most this much to the decode's bound: ``msgpack.packb`` allocates its
256 KiB packer buffer for every message LeRobot encodes, this one included (the reply itself is < 300 bytes)."""

FUZZ_SEED = 20260501
FUZZ_MIN_CASES = 400
FUZZ_MAX_CASES = 8000
FUZZ_BUDGET_S = 20.0
"""The fuzz runs at least :data:`FUZZ_MIN_CASES` cases, then more until :data:`FUZZ_BUDGET_S` seconds or
:data:`FUZZ_MAX_CASES` cases (the budget only trims extra cases: no assertion depends on the clock)."""

P = 10  # the tiny SmolVLA's prediction steps (its chunk), = H
MARKER = "__lerobot_type__"
IDENTITY = "sha256:" + "ab" * 32


# --------------------------------------------------------------------------------------------------- messages
def _capabilities(**overrides: Any) -> Any:
    from lerobot.inference import ExecutionMode, PolicyCapabilities

    features, action = _features()
    settings: dict[str, Any] = {
        "modes": (ExecutionMode.CHUNK,),
        "prediction_steps": P,
        "execution_steps": H,
        "action_interval": 1 / FPS,
        "features": tuple(features),
        "action_feature": action,
    }
    return PolicyCapabilities(**{**settings, **overrides})


def _jpeg_bomb(height: int = 4096, width: int = 4096) -> bytes:
    """A JPEG of a few hundred bytes whose frame header declares ``height × width`` pixels: an 8 × 8 black image
    whose SOF dimensions are rewritten (libjpeg fills the missing scan data, so it decodes to the full size)."""
    stream = io.BytesIO()
    Image.new("RGB", (8, 8)).save(stream, format="JPEG", quality=1)
    data = bytearray(stream.getvalue())
    i = 2
    while data[i + 1] not in (0xC0, 0xC2):  # walk the marker segments to the frame header
        i += 2 + struct.unpack(">H", data[i + 2 : i + 4])[0]
    data[i + 5 : i + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def _rgb(data: bytes, shape: list[int], encoding: str = "jpeg") -> dict[str, Any]:
    return {MARKER: "rgb", "encoding": encoding, "shape": shape, "dtype": "uint8", "channel_order": "RGB",
            "data": data}


def _tensor(data: bytes, shape: list[int], dtype: str = "float32") -> dict[str, Any]:
    return {MARKER: "tensor", "dtype": dtype, "shape": shape, "endianness": "little", "data": data}


def _pack(message_type: str, body: dict[str, Any], instance: str = "", session: str = "", request: str = "r1",
          generation: int = 0) -> bytes:
    """An envelope packed as raw MessagePack (what a hostile peer sends: no encoder-side checks)."""
    return msgpack.packb({"version": 1, "message_type": message_type, "instance_id": instance,
                          "session_id": session, "generation": generation, "request_id": request, "body": body},
                         use_bin_type=True)


def _observation_body(image: Any, task: str = "w1 w2", continuation: int = P) -> dict[str, Any]:
    from lerobot.transport import RGBImage

    body: dict[str, Any] = {
        "sequence": 1, "artifact_identity": IDENTITY, "observation_id": uuid4().hex, "capture_time": 12.5,
        "task": task, "task_version": 0, "delay": 0, "cursor": 3, "observation_cursor": 2,
        "features": {"observation.state": np.linspace(-1, 1, 6, dtype=np.float32),
                     "observation.images.front": image if isinstance(image, RGBImage) else RGBImage(image, "raw")},
        "model_continuation": None, "canonical_continuation": None,
    }
    if continuation:
        ramp = np.linspace(0, 1, continuation * 6, dtype=np.float32).reshape(continuation, 6)
        body.update(model_continuation=ramp, canonical_continuation=ramp + 1)
    return body


def _valid_messages() -> dict[str, bytes]:
    """The deployment's legitimate inbound messages, encoded by LeRobot's encoder (each kind at its largest)."""
    from lerobot.remote_inference.codec import encode_message
    from lerobot.transport import Envelope, MessageType, RGBImage

    features, action = _features()
    ids = {"instance_id": uuid4().hex, "session_id": uuid4().hex, "request_id": uuid4().hex}
    noise = np.random.default_rng(7).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    open_body = {"expected_artifact": IDENTITY, "features": [asdict(f) for f in features],
                 "action_feature": asdict(action), "semantics": SEMANTICS, "action_interval": 1 / FPS,
                 "mode": "chunk", "encoding": "jpeg", "chunk_settings": {"chunk_merge": "aligned"},
                 "required_capabilities": ["chunk_alignment"]}
    language = {**_observation_body(noise, continuation=0), "kind": "subtask", "text": "next?",
                "intent_generation": 0}
    envelopes = {
        "describe": Envelope(MessageType.DESCRIBE, request_id=ids["request_id"]),
        "open": Envelope(MessageType.OPEN, ids["instance_id"], request_id=ids["request_id"], body=open_body),
        "control": Envelope(MessageType.CONTROL, **ids, body={"operation": "reset"}),
        "observation_raw": Envelope(MessageType.OBSERVATION, **ids, body=_observation_body(noise)),
        "observation_jpeg": Envelope(MessageType.OBSERVATION, **ids,
                                     body=_observation_body(RGBImage(noise, "jpeg", 100))),
        "observation_long_task": Envelope(MessageType.OBSERVATION, **ids,
                                          body=_observation_body(noise, task="\U0001f916" * 4096)),
        "language": Envelope(MessageType.LANGUAGE_REQUEST, **ids, body=language),
    }
    return {name: encode_message(envelope) for name, envelope in envelopes.items()}


def _hostile_messages() -> dict[str, bytes]:
    """Messages of a few hundred bytes (but the last) that LeRobot's defaults decode or nearly decode."""
    bomb = _jpeg_bomb()
    return {
        "jpeg_4096x4096": _pack("describe", {"image": _rgb(bomb, [4096, 4096, 3])}),
        "jpeg_header_lies": _pack("describe", {"image": _rgb(bomb, [32, 32, 3])}),
        "raw_rgb_4096x4096": _pack("describe", {"image": _rgb(b"\0" * 64, [4096, 4096, 3], "raw")}),
        "tensor_4096x4096": _pack("describe", {"t": _tensor(b"\0" * 64, [4096, 4096])}),
        "deep_nesting": _pack("describe", {"n": [[[[[[[[[[[[0]]]]]]]]]]]]}),
        "empty_maps": _pack("describe", {"m": [{} for _ in range(4000)]}),
        "many_nodes": _pack("describe", {"m": [[0] * 30 for _ in range(30)]}),
        "over_the_byte_bound": _pack("describe", {"pad": b"\0" * 70_000}),
    }


# ------------------------------------------------------------------------------------------------- (c) limits
def test_limits_follow_the_declared_features_and_stay_within_lerobots_defaults() -> None:
    from lerobot.inference import FeatureSpec
    from lerobot.transport import CodecLimits, decode_message

    from sgac_vla.deploy.guard import declared_sizes, deployment_limits

    caps = _capabilities()
    sizes = declared_sizes(caps)
    # state 6 × 4 B, image 32 × 32 × 3 B, two continuations P × 6 × 4 B
    assert sizes.decoded_bytes == 24 + 3072 + 2 * 240 and sizes.tensor_bytes == 240
    assert (sizes.image_pixels, sizes.rank, sizes.dimension) == (32 * 32, 3, 32)
    limits = deployment_limits(caps)
    assert limits.max_image_pixels == 32 * 32  # exact: a JPEG must decode to its declared, the served, shape
    assert limits.max_tensor_bytes == 2 * 240 and limits.max_decoded_bytes == 2 * 3576  # headroom 2
    assert limits.max_payload_bytes == 2 * sizes.payload_bytes and limits.max_nodes == 2 * sizes.nodes
    assert (limits.max_rank, limits.max_dimension, limits.max_depth) == (3, 32, 8)
    assert limits.max_string_bytes == 4 * 4096  # the task: LeRobot's 4096 characters, ≤ 4 UTF-8 bytes each
    assert limits.max_payload_bytes < CodecLimits().max_payload_bytes // 500

    wider = deployment_limits(caps, headroom=3.0, max_input_chars=100)
    assert wider.max_decoded_bytes == 3 * 3576 and wider.max_tensor_bytes == 3 * 240
    assert wider.max_image_pixels == 32 * 32 and wider.max_string_bytes == 400

    # a larger deployment: two 480 × 640 cameras, a 14-dim state, RTC model space of 32, P = 50
    big = _capabilities(
        prediction_steps=50,
        model_action_dim=32,
        features=(
            FeatureSpec("observation.state", (14,), "float32", "tensor", (), SEMANTICS),
            FeatureSpec("observation.images.top", (480, 640, 3), "uint8", "rgb", (), SEMANTICS),
            FeatureSpec("observation.images.wrist", (240, 320, 3), "uint8", "rgb", (), SEMANTICS),
        ),
    )
    sizes = declared_sizes(big)
    assert sizes.image_pixels == 480 * 640 and sizes.tensor_bytes == 50 * 32 * 4  # the model continuation
    assert sizes.decoded_bytes == 14 * 4 + 480 * 640 * 3 + 240 * 320 * 3 + 50 * 32 * 4 + 50 * 6 * 4
    assert sizes.dimension == 640
    # a deployment beyond LeRobot's defaults keeps LeRobot's bounds (the guard never admits what LeRobot refuses)
    huge = _capabilities(features=(FeatureSpec("observation.images.cam", (4000, 6000, 3), "uint8", "rgb", (),
                                               SEMANTICS),))
    capped, default = asdict(deployment_limits(huge, headroom=50)), asdict(CodecLimits())
    assert all(capped[name] <= default[name] for name in default)
    assert capped["max_image_pixels"] == default["max_image_pixels"]

    # every legitimate message of the tiny deployment decodes within its limits, each at its largest
    for name, payload in _valid_messages().items():
        assert decode_message(payload, limits).message_type, name
    # one pixel row, one continuation step or one task character more than declared is refused
    from lerobot.remote_inference.codec import encode_message
    from lerobot.transport import Envelope, MessageType, ProtocolError

    ids = {"instance_id": "i", "session_id": "s", "request_id": "r"}
    for body in (_observation_body(np.zeros((33, 32, 3), np.uint8)),
                 _observation_body(np.zeros((32, 32, 3), np.uint8), continuation=2 * P + 1),
                 _observation_body(np.zeros((32, 32, 3), np.uint8), task="\U0001f916" * 4097)):
        with pytest.raises(ProtocolError):
            decode_message(encode_message(Envelope(MessageType.OBSERVATION, **ids, body=body)), limits)

    with pytest.raises(ValueError, match="headroom must be >= 1"):
        deployment_limits(caps, headroom=0.5)
    with pytest.raises(ValueError, match="max_input_chars"):
        deployment_limits(caps, max_input_chars=0)


def test_guard_flags_name_their_flag_and_lerobot_limits_leave_the_transport_unguarded() -> None:
    import draccus
    from lerobot.transport import ZenohConfig, ZenohTransport

    from sgac_vla.deploy.guard import GuardedTransport, GuardFlags, deployment_limits
    from sgac_vla.deploy.remote import SGACServerConfig

    assert SGACServerConfig.__dataclass_fields__["guard"].default_factory().limits == "deployment"  # on by default
    assert draccus.parse(GuardFlags, args=["--headroom=3"]).headroom == 3.0
    for bad, message in (({"headroom": 0.5}, "--guard.headroom must be >= 1"),
                         ({"headroom": float("nan")}, "--guard.headroom must be a finite number"),
                         ({"limits": "off"}, "--guard.limits must be 'deployment'"),
                         ({"limits": "lerobot", "headroom": 4.0}, "--guard.headroom=4.0 widens")):
        with pytest.raises(ValueError, match=message):
            GuardFlags(**bad)
    raw = ZenohTransport(ZenohConfig(connect_endpoints=["tcp/127.0.0.1:1"]))  # never opened
    caps = _capabilities()
    assert GuardFlags(limits="lerobot").transport(raw, caps) is raw
    guarded = GuardFlags(headroom=3).transport(raw, caps, max_input_chars=64)
    assert isinstance(guarded, GuardedTransport) and guarded.transport is raw
    assert guarded.limits == deployment_limits(caps, max_input_chars=64, headroom=3)
    assert guarded.config is raw.config  # every other attribute is the real transport's


class _Queue:
    """A subscriber / queryable stand-in: ``get`` pops the oldest item or raises ``queue.Empty``."""

    def __init__(self, items: list[Any]) -> None:
        self.items, self.dropped = items, 0

    def get(self, timeout: float | None = 0) -> Any:
        from queue import Empty

        if not self.items:
            raise Empty
        return self.items.pop(0)


class _Query:
    def __init__(self, payload: bytes) -> None:
        self.payload, self.replies, self.dropped = payload, [], False

    def reply(self, payload: bytes) -> bool:
        self.replies.append(payload)
        return True

    def drop(self) -> None:
        self.dropped = True


def test_wrapped_channels_pass_the_same_bytes_and_answer_a_refused_query_with_malformed(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from queue import Empty

    from lerobot.transport import ErrorCode, MessageType, decode_message

    from sgac_vla.deploy.guard import DecodeGuard, GuardedQueryable, GuardedSubscriber, deployment_limits

    guard = DecodeGuard(deployment_limits(_capabilities()))
    valid, hostile = _valid_messages(), _hostile_messages()
    secret = b"SECRET-VALUE-" * 4
    leaky = _pack("describe", {"image": _rgb(_jpeg_bomb() + secret, [4096, 4096, 3])}, request="r42")
    subscriber = GuardedSubscriber(_Queue([hostile["jpeg_4096x4096"], b"\xc1garbage", valid["observation_jpeg"]]),
                                   guard, "k/obs")  # type: ignore[arg-type]
    with caplog.at_level("WARNING", logger="sgac_vla.deploy.guard"):
        assert subscriber.get(timeout=0) is valid["observation_jpeg"]  # refused ones skipped; the same object
        with pytest.raises(Empty):
            subscriber.get(timeout=0)
        assert subscriber.dropped == 0  # other attributes are the inner channel's
        queries = [_Query(leaky), _Query(hostile["over_the_byte_bound"]), _Query(valid["describe"])]
        queryable = GuardedQueryable(_Queue(list(queries)), guard, "k/describe")  # type: ignore[arg-type]
        assert queryable.get(timeout=0) is queries[2]
    error = decode_message(queries[0].replies[0])
    assert error.message_type is MessageType.ERROR and error.request_id == "r42"  # correlated to the query
    assert error.body["code"] == ErrorCode.MALFORMED and "(shape)" in error.body["message"]
    assert queries[0].dropped and queries[1].dropped and not queries[1].replies  # over the bound: dropped unread
    assert guard.stats == {"passed": 2, "refused": {"shape": 2, "msgpack": 1, "payload_bytes": 1}}
    assert len(caplog.records) == 4 and all("reason=" in r.getMessage() for r in caplog.records)
    assert not any("SECRET" in r.getMessage() for r in caplog.records) and secret not in queries[0].replies[0]


# ---------------------------------------------------------------------------------------------------- (b) fuzz
def _traced_peak(decode: Callable[[bytes], Any], payload: bytes) -> int:
    """Peak traced bytes above the current level while ``decode(payload)`` runs (tracemalloc is running)."""
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    decode(payload)
    return tracemalloc.get_traced_memory()[1] - base


_BIG_INTS = (0, 1, 3, 32, 33, 255, 4096, 2**16, 2**31 - 1, 2**32, 2**63 - 1, -1)


def _random_value(rng: random.Random, depth: int = 0) -> Any:
    kind = rng.randrange(9 if depth < 3 else 6)
    if kind == 0:
        return rng.choice(_BIG_INTS)
    if kind == 1:
        return rng.choice(["", "rgb", "tensor", "jpeg", "raw", "float32", "uint8", "RGB", "\U0001f916" * 64,
                           "x" * rng.randrange(300)])
    if kind == 2:
        return rng.randbytes(rng.randrange(600))
    if kind == 3:
        return [rng.choice(_BIG_INTS) for _ in range(rng.randrange(1, 6))]  # a shape
    if kind == 4:
        return rng.choice([None, True, 1.5, float(2**70)])
    if kind == 5:
        return _jpeg_bomb(rng.choice([32, 64, 4096]), rng.choice([32, 4096]))
    if kind == 6:
        return [_random_value(rng, depth + 1) for _ in range(rng.randrange(40))]
    if kind == 7:
        return {f"k{i}": _random_value(rng, depth + 1) for i in range(rng.randrange(8))}
    return _rgb(_jpeg_bomb(32, 32), [32, 32, 3]) if rng.random() < 0.5 else _tensor(rng.randbytes(24), [6])


def _nodes(value: Any, path: tuple = ()) -> Iterator[tuple[tuple, Any]]:
    yield path, value
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _nodes(item, (*path, key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from _nodes(item, (*path, i))


def _replaced(tree: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(tree, dict):
        return {**tree, head: _replaced(tree[head], rest, value)}
    return [_replaced(item, rest, value) if i == head else item for i, item in enumerate(tree)]


def _mutate(rng: random.Random, seeds: list[bytes]) -> bytes:
    """One fuzz case: random bytes, or a seed message mutated at the byte or the MessagePack level."""
    seed = rng.choice(seeds)
    kind = rng.randrange(7)
    if kind == 0:
        return rng.randbytes(rng.randrange(2048))
    if kind == 1:  # flip bytes
        data = bytearray(seed)
        for _ in range(rng.randrange(1, 9)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        return bytes(data)
    if kind == 2:  # truncate, or splice two seeds
        other = rng.choice(seeds)
        return seed[: rng.randrange(len(seed))] + (other[rng.randrange(len(other)) :] if rng.random() < 0.5 else b"")
    if kind == 3:  # a MessagePack length header claiming a huge container, string or byte string
        at = rng.randrange(len(seed))
        length = rng.choice((4096, 2**16, 2**31 - 1, 2**32 - 1))
        header = rng.choice([b"\xdd", b"\xdf", b"\xdb", b"\xc6"]) + struct.pack(">I", length)
        return seed[:at] + header + seed[at:]
    if kind == 4:  # insert random bytes
        at = rng.randrange(len(seed))
        return seed[:at] + rng.randbytes(rng.randrange(1, 64)) + seed[at:]
    tree = msgpack.unpackb(seed, raw=False, strict_map_key=False)
    for _ in range(rng.randrange(1, 4)):  # replace some values of the decoded tree, re-pack
        path, _ = rng.choice(list(_nodes(tree)))
        tree = _replaced(tree, path, _random_value(rng))
    try:
        return msgpack.packb(tree, use_bin_type=True)
    except (TypeError, ValueError, OverflowError):
        return seed


def test_the_guards_decode_peaks_within_k_times_message_plus_declared_size() -> None:
    from lerobot.transport import CodecLimits, decode_message

    from sgac_vla.deploy.guard import REASONS, DecodeGuard, declared_sizes, deployment_limits

    caps = _capabilities()
    declared = declared_sizes(caps).decoded_bytes  # D
    guard = DecodeGuard(deployment_limits(caps))
    valid, hostile = _valid_messages(), _hostile_messages()
    seeds = [*valid.values(), *hostile.values()]
    rng = random.Random(FUZZ_SEED)
    outcomes: dict[str, int] = {}
    worst = 0.0

    Image.init()  # Pillow imports its format plugins once, on the first image it cannot identify
    for seed in seeds:  # and first calls import what they need
        guard.error_reply(seed, guard.refusal(seed) or "malformed")
    started = time.monotonic()
    tracemalloc.start()
    try:
        cases = 0
        while cases < FUZZ_MIN_CASES or (cases < FUZZ_MAX_CASES and time.monotonic() - started < FUZZ_BUDGET_S):
            payload = seeds[cases] if cases < len(seeds) else _mutate(rng, seeds)
            verdict: list[str | None] = []
            peak = _traced_peak(lambda p, verdict=verdict: verdict.append(guard.refusal(p)), payload)
            bound = K * (len(payload) + declared)
            assert peak <= bound, (cases, len(payload), peak, bound, verdict)
            worst = max(worst, peak / (len(payload) + declared))
            if verdict[0] is not None:  # a refused query's error reply: its header parse and MessagePack's packer
                reply_peak = _traced_peak(lambda p, reason=verdict[0]: guard.error_reply(p, reason), payload)
                assert reply_peak <= REPLY_BYTES + bound, (cases, len(payload), reply_peak, verdict)
            outcomes[verdict[0] or "passed"] = outcomes.get(verdict[0] or "passed", 0) + 1
            cases += 1
        # the same measure for LeRobot's own default limits on one hostile message: far past the bound
        bomb = hostile["jpeg_4096x4096"]
        assert len(bomb) < 1000
        default_peak = _traced_peak(lambda p: decode_message(p, CodecLimits()), bomb)
    finally:
        tracemalloc.stop()
    # without the guard the bound fails by a factor of ~1000: a 48 MiB array (traced twice) from 813 bytes
    bomb_bound = K * (len(bomb) + declared)
    assert guard.refusal(bomb) == "shape" and default_peak > 90e6 > 1000 * bomb_bound
    assert cases >= FUZZ_MIN_CASES and set(outcomes) <= {*REASONS, "passed"}
    assert outcomes["passed"] >= len(valid) and sum(outcomes.values()) - outcomes["passed"] >= FUZZ_MIN_CASES // 2
    assert {"payload_bytes", "header", "shape", "structure", "msgpack", "jpeg"} <= set(outcomes)
    print(f"fuzz: {cases} cases, worst peak {worst:.2f} × (n + D), outcomes {outcomes}")


# ------------------------------------------------------------------------------------------ (a) a real server
@pytest.fixture(scope="module")
def guarded_server(checkpoint: Path) -> Iterator[tuple[int, Any]]:  # noqa: F811
    """``sgac-policy-server``'s service for the tiny SmolVLA, default flags (the guard on), serving on a thread."""
    from sgac_vla.deploy.remote import build_service

    port = _free_port()
    service = build_service(_server_config(checkpoint, port))
    with _serving(service.serve, service.stop):
        yield port, service


def _wait_for(condition: Callable[[], bool], what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def test_a_guarded_server_refuses_hostile_messages_and_still_serves(guarded_server: tuple[int, Any]) -> None:
    from lerobot.inference import ChunkRequest, ExecutionMode
    from lerobot.policies import QueueSnapshot
    from lerobot.remote_inference.protocol import deployment_prefix, instance_prefix, session_prefix
    from lerobot.transport import ErrorCode, MessageType, ZenohConfig, ZenohTransport, decode_message

    from sgac_vla.deploy.guard import GuardedTransport, deployment_limits

    port, service = guarded_server
    transport = service.server.transport
    assert isinstance(transport, GuardedTransport)  # on by default
    assert transport.limits == deployment_limits(service.runner.capabilities)
    client = _connect(port)  # admission (describe, open, control reset) passes the guard
    peer = ZenohTransport(ZenohConfig(connect_endpoints=[f"tcp/127.0.0.1:{port}"]))
    try:
        peer.open()
        instance = service.worker.instance_id
        hostile = _hostile_messages()
        # queries: any peer can reach describe and open; each hostile one gets a MALFORMED error, or nothing
        for key, payload, reason in (
            (deployment_prefix(DEPLOYMENT) + "/describe", hostile["jpeg_4096x4096"], "shape"),
            (instance_prefix(DEPLOYMENT, instance) + "/open", hostile["tensor_4096x4096"], "shape"),
            (deployment_prefix(DEPLOYMENT) + "/describe", hostile["deep_nesting"], "structure"),
        ):
            replies = peer.query(key, payload, 10.0)
            error = decode_message(replies[0])
            assert error.message_type is MessageType.ERROR and error.body["code"] == ErrorCode.MALFORMED
            assert f"({reason})" in error.body["message"]
        for name in ("over_the_byte_bound", "many_nodes"):  # no header within the limits: dropped, no reply
            assert peer.query(deployment_prefix(DEPLOYMENT) + "/describe", hostile[name], 10.0) == []
        # the admitted session's observation channel: a 4096² JPEG bomb with the right ids, garbage, oversize
        key = session_prefix(DEPLOYMENT, instance, client.session_id) + "/obs"
        bomb = {**_observation_body(np.zeros((32, 32, 3), np.uint8)),
                "features": {"observation.state": _tensor(b"\0" * 24, [6]),
                             "observation.images.front": _rgb(_jpeg_bomb(), [4096, 4096, 3])}}
        bomb.pop("model_continuation"), bomb.pop("canonical_continuation")
        observation = _pack("observation", bomb, instance, client.session_id, uuid4().hex, client.generation)
        assert len(observation) < 1500  # the 813-byte bomb inside a complete observation
        expected = {"shape": 2, "structure": 2, "payload_bytes": 1}
        assert transport.stats["refused"] == expected  # a query is answered (or dropped) after it is counted
        for payload, reason in ((observation, "shape"), (b"\xc1" + bytes(300), "msgpack"),
                                (bytes(transport.limits.max_payload_bytes + 1), "payload_bytes")):
            expected[reason] = expected.get(reason, 0) + 1
            peer.publish(key, payload)  # one at a time: the server's observation channel holds one message

            def counted(expected: dict[str, int] = expected) -> bool:
                return transport.stats["refused"] == expected

            _wait_for(counted, f"the refusal counts {expected}")
    finally:
        peer.close()
    try:  # the server still serves the admitted client
        request = ChunkRequest(_observation(0), QueueSnapshot(0, 0, 0, None, None, ()), uuid4().hex,
                               client.generation, ExecutionMode.CHUNK, 0, time.monotonic())
        chunk = client.infer(request).canonical_actions
        assert tuple(chunk.shape) == (H, 6) and bool(chunk.isfinite().all())
    finally:
        client.close()
    stats = transport.stats
    assert stats["refused"] == expected and stats["passed"] >= 5  # describe, open, reset, observation, close
    assert service.worker.descriptor["failure"] is None
