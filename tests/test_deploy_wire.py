"""Hostile payloads against the async policy server and the robot client, through real gRPC on 127.0.0.1.

Each refused call must: run nothing (a code-running payload's marker file is never created), end with a clear
gRPC status, and leave the server (or client) serving — a valid call right after it works.
"""

from __future__ import annotations

import logging
import os
import pickle
import subprocess
import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import grpc
import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks

from sgac_vla.deploy import wire
from sgac_vla.deploy.async_server import SGACPolicyServer, SGACPolicyServerConfig
from sgac_vla.deploy.secure import (
    ClientSecurity,
    SafeActionReceiver,
    SecurityOptions,
    build_server,
    client_channel,
    is_loopback,
)

TOKEN = "s3cret-token"
AUTH = (("authorization", f"Bearer {TOKEN}"),)


# ---------------------------------------------------------------------------------------------- payloads
class _RunsCode:
    """A payload whose unpickling calls ``fn(*args)`` (what an attacker sends)."""

    def __init__(self, fn: Any, *args: Any) -> None:
        self.fn, self.args = fn, args

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return self.fn, self.args


def _open_payload(marker: Path) -> bytes:
    return pickle.dumps(_RunsCode(open, str(marker), "w"))  # creates the marker file when unpickled


def _system_payload(marker: Path) -> bytes:
    return pickle.dumps(_RunsCode(os.system, f"touch {marker}"))


def _eval_payload(marker: Path) -> bytes:
    return pickle.dumps(_RunsCode(eval, f"open({str(marker)!r}, 'w')"))


def _storage_payload(marker: Path) -> bytes:
    """torch.storage._load_from_bytes is on the path of every pickled tensor; LeRobot's peers would torch.load
    its bytes with weights_only=False."""
    import io

    inner = io.BytesIO()
    torch.save(_RunsCode(open, str(marker), "w"), inner)
    return pickle.dumps(_RunsCode(torch.storage._load_from_bytes, inner.getvalue()))


PAYLOADS = {"open": _open_payload, "os.system": _system_payload, "eval": _eval_payload,
            "tensor storage": _storage_payload}


def _observation(timestep: int = 3, **changes: Any) -> TimedObservation:
    obs = TimedObservation(
        timestamp=1.0, timestep=timestep, must_go=True,
        observation={"shoulder_pan.pos": 0.5, "front": np.zeros((8, 8, 3), np.uint8), "task": "pick"},
    )
    for name, value in changes.items():
        setattr(obs, name, value)
    return obs


def _specs() -> RemotePolicyConfig:
    return RemotePolicyConfig("diffusion", "in-memory", {"observation.state": {"dtype": "float32", "shape": (6,)}}, 4)


# ---------------------------------------------------------------------------------------------- the codec alone
@pytest.mark.parametrize("kind", ["observation", "policy_config", "actions"])
@pytest.mark.parametrize("payload", sorted(PAYLOADS))
def test_the_codec_runs_no_code_a_message_carries(tmp_path: Path, payload: str, kind: str) -> None:
    marker = tmp_path / "pwned"
    with pytest.raises(wire.RefusedMessage, match="undecodable"):
        wire.decode(PAYLOADS[payload](marker), kind)
    assert not marker.exists()


def test_the_codec_decodes_the_protocols_messages_and_refuses_wrong_types() -> None:
    obs = wire.decode(pickle.dumps(_observation()), "observation")
    assert obs.get_timestep() == 3 and obs.observation["front"].shape == (8, 8, 3)
    chunk = [TimedAction(1.0, t, torch.randn(6)) for t in range(4)]
    decoded = wire.decode(pickle.dumps(chunk), "actions")
    assert all(torch.equal(a.get_action(), b.get_action()) for a, b in zip(decoded, chunk, strict=True))
    assert wire.decode(pickle.dumps(_specs()), "policy_config").actions_per_chunk == 4
    with pytest.raises(wire.RefusedMessage, match="observation must be a TimedObservation, got RemotePolicyConfig"):
        wire.decode(pickle.dumps(_specs()), "observation")
    with pytest.raises(wire.RefusedMessage, match="timestep must be an integer, got '3'"):
        wire.decode(pickle.dumps(_observation(timestep="3")), "observation")  # type: ignore[arg-type]
    with pytest.raises(wire.RefusedMessage, match=r"unexpected fields \['sgac_client'\]"):  # no smuggled state
        wire.decode(pickle.dumps(_observation(sgac_client="someone else")), "observation")
    with pytest.raises(wire.RefusedMessage, match="action must be a floating-point tensor"):
        wire.decode(pickle.dumps([TimedAction(1.0, 1, "rm -rf /")]), "actions")  # type: ignore[arg-type]
    with pytest.raises(wire.RefusedMessage, match="undecodable"):
        wire.decode(b"\x80\x04not a pickle", "observation")
    with pytest.raises(wire.MessageTooLarge, match="exceeds the limit of 100 bytes"):
        wire.decode(pickle.dumps(_observation()), "observation", max_bytes=100)


def test_the_codec_refuses_allocations_beyond_the_message() -> None:
    bomb = pickle.dumps(_RunsCode(np.ndarray, (10**6, 10**6)))  # would be 8 TB
    with pytest.raises(wire.RefusedMessage):
        wire.decode(bomb, "observation")
    bomb = pickle.dumps(_RunsCode(bytearray, 10**12))
    with pytest.raises(wire.RefusedMessage):
        wire.decode(bomb, "observation")


# ---------------------------------------------------------------------------------------------- a real server
@pytest.fixture
def served(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Any:
    """A SGACPolicyServer on 127.0.0.1 (token required, 64 KiB limit) and a stub to call it."""
    monkeypatch.chdir(tmp_path)  # LeRobot's async modules write ./logs
    loaded: list[RemotePolicyConfig] = []

    def loader(specs: RemotePolicyConfig) -> tuple[Any, Any, Any]:
        loaded.append(specs)
        return None, None, None  # nothing to guide: the call's decoding is what is tested

    security = SecurityOptions(token=TOKEN, max_message_mb=1 / 16)
    config = SGACPolicyServerConfig(port=8080, fps=30, obs_queue_timeout=0.05, security=security)
    assert config.host == "127.0.0.1"  # the default bind is local
    policy_server = SGACPolicyServer(config, policy_loader=loader)
    server, port = build_server(policy_server, "127.0.0.1", 0, security)
    server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = services_pb2_grpc.AsyncInferenceStub(channel)
    try:
        yield SimpleNamespace(server=policy_server, stub=stub, loaded=loaded, port=port)
    finally:
        channel.close()
        server.stop(grace=None)


def _send_observation(stub: Any, data: bytes, metadata: Any = AUTH) -> Any:
    return stub.SendObservations(send_bytes_in_chunks(data, services_pb2.Observation), metadata=metadata)


def _chunks(data: bytes, size: int) -> Any:
    """LeRobot's chunked transfer in ``size``-byte pieces (each below gRPC's limit, the whole above the server's)."""
    from lerobot.transport.utils import TransferState

    pieces = [data[i : i + size] for i in range(0, len(data), size)]
    for i, piece in enumerate(pieces):
        state = TransferState.TRANSFER_BEGIN if i == 0 else TransferState.TRANSFER_MIDDLE
        if i == len(pieces) - 1:
            state = TransferState.TRANSFER_END
        yield services_pb2.Observation(transfer_state=state, data=piece)


def _status(call: Any) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as refused:
        call()
    return refused.value.code(), refused.value.details()


@pytest.mark.parametrize("payload", sorted(PAYLOADS))
def test_code_running_policy_instructions_and_observations_run_nothing_and_the_server_keeps_serving(
    served: Any, tmp_path: Path, payload: str
) -> None:
    marker = tmp_path / "pwned"
    data = PAYLOADS[payload](marker)
    code, details = _status(lambda: served.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=data),
                                                                        metadata=AUTH))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "policy instructions refused" in details
    code, details = _status(lambda: _send_observation(served.stub, data))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "observation refused" in details
    assert not marker.exists()
    # still serving: valid calls work
    served.stub.Ready(services_pb2.Empty(), metadata=AUTH)
    served.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(_specs())), metadata=AUTH)
    assert [s.pretrained_name_or_path for s in served.loaded] == ["in-memory"]
    _send_observation(served.stub, pickle.dumps(_observation()))
    queued = served.server.observation_queue.get(timeout=1)
    assert queued.get_timestep() == 3 and queued.sgac_client.startswith("ipv4:127.0.0.1")


def test_wrong_types_and_oversize_messages_are_refused_with_their_status(served: Any) -> None:
    code, details = _status(lambda: _send_observation(served.stub, pickle.dumps(_specs())))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "must be a TimedObservation" in details
    bad = pickle.dumps(_observation(timestep=2.5))
    code, details = _status(lambda: _send_observation(served.stub, bad))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "timestep must be an integer, got 2.5" in details
    code, details = _status(lambda: served.stub.SendPolicyInstructions(
        services_pb2.PolicySetup(data=pickle.dumps(_observation())), metadata=AUTH))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "must be a RemotePolicyConfig" in details
    big = pickle.dumps(_observation(observation={"front": np.zeros((256, 256, 3), np.uint8)}))  # 196 KiB > 64 KiB
    code, _ = _status(lambda: _send_observation(served.stub, big))  # one 196 KiB chunk: gRPC's own limit
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
    code, details = _status(lambda: served.stub.SendObservations(_chunks(big, 16 * 1024), metadata=AUTH))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "exceeds the limit of 65536 bytes" in details
    code, _ = _status(lambda: served.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=big), metadata=AUTH))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert served.server.observation_queue.empty() and served.loaded == []
    _send_observation(served.stub, pickle.dumps(_observation()))  # still serving
    assert served.server.observation_queue.get(timeout=1).get_timestep() == 3


@pytest.mark.parametrize("metadata", [(), (("authorization", "Bearer wrong"),), (("authorization", TOKEN),)],
                         ids=["missing", "wrong", "no-scheme"])
def test_every_call_without_the_token_is_unauthenticated(served: Any, tmp_path: Path, metadata: Any) -> None:
    marker = tmp_path / "pwned"
    calls = {
        "Ready": lambda: served.stub.Ready(services_pb2.Empty(), metadata=metadata),
        "GetActions": lambda: served.stub.GetActions(services_pb2.Empty(), metadata=metadata),
        "SendPolicyInstructions": lambda: served.stub.SendPolicyInstructions(
            services_pb2.PolicySetup(data=pickle.dumps(_specs())), metadata=metadata),
        "SendObservations": lambda: _send_observation(served.stub, _open_payload(marker), metadata=metadata),
    }
    for name, call in calls.items():
        code, details = _status(call)
        assert code == grpc.StatusCode.UNAUTHENTICATED, name
        assert "needs its shared token" in details
    assert served.loaded == [] and served.server.observation_queue.empty() and not marker.exists()
    served.stub.Ready(services_pb2.Empty(), metadata=AUTH)  # the right token still works


def test_the_default_loader_path_decodes_safely_too(tmp_path: Path) -> None:
    server = SGACPolicyServer(SGACPolicyServerConfig(port=9126, fps=30))  # LeRobot's own loading
    marker = tmp_path / "pwned"
    with pytest.raises(wire.WireError, match="policy instructions refused"):
        server.SendPolicyInstructions(SimpleNamespace(data=_open_payload(marker)), context=None)
    assert not marker.exists() and server.policy is None


def test_a_policy_outside_the_allowed_list_is_refused(tmp_path: Path) -> None:
    security = SecurityOptions(allowed_policies=["lerobot/pi0"])
    server = SGACPolicyServer(SGACPolicyServerConfig(port=9127, fps=30, security=security),
                              policy_loader=lambda specs: (None, None, None))
    with pytest.raises(wire.WireError, match="not in --security.allowed_policies") as refused:
        server.SendPolicyInstructions(SimpleNamespace(data=pickle.dumps(_specs())), context=None)
    assert refused.value.status == "PERMISSION_DENIED"


# ---------------------------------------------------------------------------------------------- binding
def test_a_network_bind_needs_token_and_tls(tmp_path: Path) -> None:
    servicer = services_pb2_grpc.AsyncInferenceServicer()
    with pytest.raises(ValueError, match=r"--host=0.0.0.0 serves the network: that needs a token .* and TLS"):
        build_server(servicer, "0.0.0.0", 0, SecurityOptions())
    with pytest.raises(ValueError, match="needs TLS"):
        build_server(servicer, "0.0.0.0", 0, SecurityOptions(token="t"))
    server, port = build_server(servicer, "0.0.0.0", 0, SecurityOptions(allow_insecure_network=True))
    assert port > 0
    server.stop(grace=None)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.10") and not is_loopback("robot.lan")


def test_the_server_flags_parse_and_a_network_host_without_security_refuses_to_start(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import sys

    import sgac_vla.deploy.async_server as async_server

    monkeypatch.setattr(async_server.SGACPolicyServer, "__init__", lambda self, cfg: setattr(self, "_token", None))
    monkeypatch.setattr(sys, "argv", ["sgac-policy-server", "--host=0.0.0.0", "--port=9129"])
    with pytest.raises(SystemExit, match="sgac-policy-server: --host=0.0.0.0 serves the network"):
        async_server.serve()
    parsed = async_server.SGACPolicyServerConfig(security=SecurityOptions(token_file="t", max_message_mb=8))
    assert parsed.security.max_message_bytes == 8 * 2**20
    with pytest.raises(ValueError, match="--security.tls_cert and --security.tls_key go together"):
        SecurityOptions(tls_cert="cert.pem")


def test_tls_and_token_from_the_client_side(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
         "-days", "2", "-subj", "/CN=sgac-test", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True, capture_output=True,
    )
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    security = SecurityOptions(token_file=str(token_file), tls_cert=str(cert), tls_key=str(key))
    policy_server = SGACPolicyServer(SGACPolicyServerConfig(port=9128, fps=30, security=security),
                                     policy_loader=lambda specs: (None, None, None))
    server, port = build_server(policy_server, "127.0.0.1", 0, security)
    server.start()
    try:
        good = client_channel(f"127.0.0.1:{port}", ClientSecurity(token_file=str(token_file), root_cert=str(cert)))
        services_pb2_grpc.AsyncInferenceStub(good).Ready(services_pb2.Empty(), timeout=10)
        good.close()
        no_token = client_channel(f"127.0.0.1:{port}", ClientSecurity(root_cert=str(cert)))
        code, _ = _status(lambda: services_pb2_grpc.AsyncInferenceStub(no_token).Ready(services_pb2.Empty(),
                                                                                       timeout=10))
        assert code == grpc.StatusCode.UNAUTHENTICATED
        no_token.close()
        plaintext = client_channel(f"127.0.0.1:{port}", ClientSecurity(token=TOKEN))
        code, _ = _status(lambda: services_pb2_grpc.AsyncInferenceStub(plaintext).Ready(services_pb2.Empty(),
                                                                                        timeout=5))
        assert code == grpc.StatusCode.UNAVAILABLE  # a plaintext client cannot talk to the TLS server
        plaintext.close()
    finally:
        server.stop(grace=None)


# ---------------------------------------------------------------------------------------------- the robot side
class _HostileServer(services_pb2_grpc.AsyncInferenceServicer):
    """A malicious policy server: its first chunks run code when pickle.loads'ed, then a valid chunk."""

    def __init__(self, replies: list[bytes]) -> None:
        self.replies = replies

    def GetActions(self, request: Any, context: Any) -> Any:  # noqa: N802 - gRPC name
        return services_pb2.Actions(data=self.replies.pop(0) if self.replies else b"")


class _Receiver(SafeActionReceiver):
    """The parts of LeRobot's RobotClient that receive_actions uses, without a robot."""

    def __init__(self, stub: Any) -> None:
        self.stub = stub
        self.start_barrier = threading.Barrier(1)
        self.logger = logging.getLogger("test_receiver")
        self.config = SimpleNamespace(client_device="cpu", aggregate_fn=None)
        self.action_chunk_size = -1
        self.must_go = threading.Event()
        self.merged: list[list[TimedAction]] = []

    @property
    def running(self) -> bool:
        return not self.merged

    def _aggregate_action_queues(self, actions: list[TimedAction], aggregate_fn: Any = None) -> None:
        self.merged.append(actions)


def test_the_robot_client_runs_no_code_a_server_sends_and_keeps_receiving(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    valid = [TimedAction(1.0, t, torch.ones(6)) for t in range(3)]
    replies = [_open_payload(marker), _storage_payload(marker), pickle.dumps(_observation()), pickle.dumps(valid)]
    server, port = build_server(_HostileServer(replies), "127.0.0.1", 0, SecurityOptions())
    server.start()
    channel = client_channel(f"127.0.0.1:{port}", ClientSecurity())
    try:
        receiver = _Receiver(services_pb2_grpc.AsyncInferenceStub(channel))
        receiver.receive_actions()
    finally:
        channel.close()
        server.stop(grace=None)
    assert not marker.exists()
    assert receiver.refused_chunks == 3
    assert [a.get_timestep() for a in receiver.merged[0]] == [0, 1, 2] and receiver.must_go.is_set()
