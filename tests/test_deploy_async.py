"""policy_server + robot_client on loopback (127.0.0.1) with a tiny π0, self-guidance on the server and AC on
the client, driving LeRobot's real SO-101 follower on the fake Feetech bus."""

from __future__ import annotations

import math
import socket
import threading
from concurrent import futures
from pathlib import Path

import pytest
import torch

from sgac_vla.testing.so101_policies import ACTION_NAMES, build_tiny_so101_pi0, offline_paligemma_tokenizer, so101_stats
from sgac_vla.testing.so_hardware import patch_robot_factories

pytestmark = [pytest.mark.slow, pytest.mark.serial]  # real-time gRPC loopbacks at 30 fps: alone on the machine


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def test_policy_server_and_robot_client_loopback_with_sg(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # LeRobot's async modules write ./logs
    import grpc
    from lerobot.async_inference.configs import RobotClientConfig
    from lerobot.cameras.opencv import OpenCVCameraConfig
    from lerobot.policies import make_pre_post_processors
    from lerobot.robots.so_follower import SO101FollowerConfig
    from lerobot.transport import services_pb2_grpc

    from sgac_vla.deploy.async_server import (
        SGACPolicyServer,
        SGACPolicyServerConfig,
        SGACRobotClient,
        SGACServerOptions,
    )
    from sgac_vla.deploy.safety import ActionBounds

    offline_paligemma_tokenizer(monkeypatch)
    robots = patch_robot_factories(monkeypatch, async_client=True)
    policy = build_tiny_so101_pi0()
    pre, post = make_pre_post_processors(policy.config, dataset_stats=so101_stats())

    port = _free_port()
    server = SGACPolicyServer(
        SGACPolicyServerConfig(
            host="127.0.0.1",
            port=port,
            fps=30,
            inference_latency=0.0,
            obs_queue_timeout=0.5,
            sgac=SGACServerOptions(w=1.5),
        ),
        policy_loader=lambda specs: (policy, pre, post),
    )
    grpc_server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(server, grpc_server)
    assert grpc_server.add_insecure_port(f"127.0.0.1:{port}") == port
    grpc_server.start()
    client = None
    try:
        config = RobotClientConfig(
            policy_type="pi0",
            pretrained_name_or_path="in-memory",
            robot=SO101FollowerConfig(
                port="/dev/fake",
                cameras={"front": OpenCVCameraConfig(index_or_path=0, width=32, height=32, fps=30)},
            ),
            actions_per_chunk=10,
            task="w1 w2",
            server_address=f"127.0.0.1:{port}",
            chunk_size_threshold=0.6,
            fps=30,
        )
        bounds = ActionBounds.from_stats(so101_stats()["action"], ACTION_NAMES, source="quantile")
        client = SGACRobotClient(config, tau=0.97, bounds=bounds)
        assert client.start()
        receiver = threading.Thread(target=client.receive_actions, daemon=True)
        receiver.start()
        bus = robots[0].bus
        stopper = threading.Thread(target=_stop_after, args=(client, bus, 40), daemon=True)
        stopper.start()
        client.control_loop(task=config.task)
        stopper.join(timeout=30)
        client.stop()
        receiver.join(timeout=5)
    finally:
        grpc_server.stop(grace=None)
        if client is not None and client.running:
            client.stop()

    assert len(bus.goal_writes) >= 40
    # SG per client: the first chunk after Ready is unguided, later ones are guided by that client's past
    chunks = server.trace
    assert len(chunks) >= 2 and len({c["client"] for c in chunks}) == 1
    assert chunks[0]["past_timestep"] is None and not chunks[0]["guided"]
    assert any(c["guided"] and c["lag_steps"] is not None and c["lag_steps"] >= 0 for c in chunks[1:])
    # AC merged on the client; clamp kept actions inside the quantile bounds
    assert client.ac.trace and any(not math.isnan(m["similarity"]) for m in client.ac.trace)
    assert client.clamp.actions_seen >= 40 and client.clamp.actions_clamped > 0
    sent = torch.tensor([[w[j.removesuffix(".pos")] for j in ACTION_NAMES] for w in bus.goal_writes])
    assert bool((sent >= bounds.low.float() - 1e-4).all() and (sent <= bounds.high.float() + 1e-4).all())
    assert server.timer.report().policy_calls == len(chunks)


def _stop_after(client: object, bus: object, writes: int) -> None:
    import time

    deadline = time.monotonic() + 25
    while time.monotonic() < deadline and len(bus.goal_writes) < writes:  # type: ignore[attr-defined]
        time.sleep(0.02)
    client.shutdown_event.set()  # type: ignore[attr-defined]  # the loop ends; the test then disconnects


def test_server_cli_flags_parse_into_the_server_config(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    import sgac_vla.deploy.async_server as async_server

    class Parsed(Exception):
        pass

    seen: list[object] = []

    def capture(cfg: object) -> None:
        seen.append(cfg)
        raise Parsed  # stop before a gRPC server starts

    monkeypatch.setattr(async_server, "SGACPolicyServer", capture)
    argv = ["sgac-policy-server", "--host=127.0.0.1", "--port=9123", "--fps=30", "--sgac.w=1.5"]
    monkeypatch.setattr(sys, "argv", [*argv, "--sgac.delta_t=2", "--sgac.method=velocity"])
    with pytest.raises(Parsed):
        async_server.serve()
    (cfg,) = seen
    assert isinstance(cfg, async_server.SGACPolicyServerConfig)
    assert (cfg.host, cfg.port, cfg.fps) == ("127.0.0.1", 9123, 30)
    assert (cfg.sgac.w, cfg.sgac.delta_t, cfg.sgac.method) == (1.5, 2, "velocity")


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"method": "steer"}, "one of .*got 'steer'"),
        ({"method": "activation"}, "needs --sgac.layers"),
        ({"layers": [-1]}, "applies to --sgac.method=activation only"),
        ({"mode": "fast"}, "'batched' or 'cached', got 'fast'"),
        ({"delta_t": 0}, "delta_t must be an integer ≥ 1, got 0"),
        ({"w": -1}, r"--sgac.w \(guidance weight\) must be a finite number >= 0, got -1"),
    ],
)
def test_bad_server_sgac_flags_are_rejected_by_name(options: dict[str, object], message: str) -> None:
    from sgac_vla.deploy.async_server import SGACServerOptions

    with pytest.raises(ValueError, match=message):
        SGACServerOptions(**options)  # type: ignore[arg-type]


def test_server_with_a_negative_w_refuses_to_start(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    import sgac_vla.deploy.async_server as async_server

    started: list[object] = []
    monkeypatch.setattr(async_server, "SGACPolicyServer", lambda cfg: started.append(cfg))
    monkeypatch.setattr(sys, "argv", ["sgac-policy-server", "--port=9124", "--sgac.w=-1"])
    from draccus.utils import ParsingError

    with pytest.raises(ParsingError) as refused:  # draccus wraps the flag's own error
        async_server.serve()
    assert "--sgac.w (guidance weight) must be a finite number >= 0, got -1" in str(refused.value.__cause__)
    assert started == []


def test_a_policy_the_server_cannot_guide_is_not_left_installed() -> None:
    import pickle
    from types import SimpleNamespace

    from lerobot.async_inference.helpers import RemotePolicyConfig

    from sgac_vla.deploy.async_server import SGACPolicyServer, SGACPolicyServerConfig

    server = SGACPolicyServer(
        SGACPolicyServerConfig(host="127.0.0.1", port=9125, fps=30),
        policy_loader=lambda specs: (torch.nn.Linear(2, 2), None, None),  # not a LeRobot policy
    )
    specs = RemotePolicyConfig("pi0", "unused", {}, actions_per_chunk=4)
    with pytest.raises(TypeError, match="SGACPolicy supports LeRobot"):
        server.SendPolicyInstructions(SimpleNamespace(data=pickle.dumps(specs)), context=None)
    assert server.policy is None  # never an unguided policy served under SG's name
