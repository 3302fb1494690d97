"""Self-guidance on LeRobot's gRPC async inference: ``policy_server`` side SG, ``robot_client`` side AC.

LeRobot 0.6.1's async stack splits a deployment in two processes: the ``robot_client`` runs the 30 Hz control
loop and streams observations; the ``policy_server`` answers each observation with a chunk of timed actions
(``policy.predict_action_chunk``), which the client merges into its action queue.

* :class:`SGACPolicyServer` wraps the policy the client asks for in
  :class:`~sgac_vla.denoising.sgac_policy.SGACPolicy` (guidance in place), so every chunk is guided. **The
  past is kept per client**: observations are tagged with the gRPC peer that sent them; the guidance history
  belongs to one client at a time and is reset when a client calls ``Ready`` (a new episode) or when a chunk
  is requested for a different client than the previous one, so one arm's past never guides another arm's
  chunk. The server only sees the observations the client sends (one per chunk, when the client's queue runs
  low), so s_{t−Δt} is the previous *sent* observation of that client; :attr:`SGACPolicyServer.trace`
  records the actual lag in control steps for each chunk.
* :class:`SGACRobotClient` merges incoming chunks by adaptive chunking instead of LeRobot's weighted average:
  at the first timestep both the queue and the new chunk cover, it keeps the queued plan while
  cos(queued, new) ≥ τ (only appending the new chunk's later timesteps) and otherwise replaces the overlap
  by the new chunk. **AC runs on the client**: the queue lives there, so the decision costs no round trip
  and no server state, and the server's latency is that of one guided chunk. It also clamps every action to
  the dataset's bounds before ``robot.send_action`` (``max_relative_target`` then applies in the robot) and
  times the loop.

Security (:mod:`sgac_vla.deploy.wire`, :mod:`sgac_vla.deploy.secure`): LeRobot's transport pickles its messages;
both sides here decode every message with an allow-list unpickler (only the protocol's types: no code a peer sends
ever runs), check its fields and refuse it above a size limit; a refused call ends with a clear gRPC status
(``INVALID_ARGUMENT``, ``RESOURCE_EXHAUSTED``) and the server keeps serving. Optional: a shared token on every
call (``UNAUTHENTICATED`` without it) and TLS. The server binds 127.0.0.1 by default and refuses a network host
without token and TLS.

Run (see ``docs/deploy_so100.md``)::

    python -m sgac_vla.deploy.async_server --host=127.0.0.1 --port=8080 --fps=30 --sgac.w=1.0
    # on a network: --host=0.0.0.0 --security.token_file=token --security.tls_cert=cert.pem --security.tls_key=key.pem
    # client: SGACRobotClient(..., security=ClientSecurity(token_file=..., root_cert=...)), docs/deploy_so100.md 3

No ``from __future__ import annotations`` here: ``draccus.wrap`` parses into the *annotation object* of
``serve``'s parameter, which must be the dataclass itself, not its name as a string.
"""

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import draccus
import torch
from lerobot.async_inference.configs import PolicyServerConfig, RobotClientConfig
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.async_inference.robot_client import RobotClient

from sgac_vla.composition import SGACConfig
from sgac_vla.denoising.sgac_policy import SGACPolicy
from sgac_vla.deploy.flags import GuidanceFlags
from sgac_vla.deploy.guidance_trace import chunk_was_guided
from sgac_vla.deploy.safety import ActionBounds, ActionClamp
from sgac_vla.deploy.secure import (
    ClientSecurity,
    SafeActionReceiver,
    SecurityOptions,
    abort,
    build_server,
    check_token,
    client_channel,
    receive_stream,
)
from sgac_vla.deploy.timing import ControlTimer
from sgac_vla.deploy.wire import WireError, decode
from sgac_vla.execution.rules import PAPER_TAU, AdaptiveChunkingRule, Metric, RowState

__all__ = [
    "ClientSecurity",
    "SecurityOptions",
    "SGACServerOptions",
    "SGACPolicyServerConfig",
    "SGACPolicyServer",
    "ACMerge",
    "SGACRobotClient",
    "PolicyLoader",
    "serve",
]

logger = logging.getLogger(__name__)

PolicyLoader = Callable[[RemotePolicyConfig], tuple[Any, Any, Any]]
"""``loader(specs) -> (policy, preprocessor, postprocessor)`` for the policy a client asks for."""


@dataclass
class SGACServerOptions(GuidanceFlags):
    """The server's ``--sgac.*`` flags: the guidance flags ``sgac-rollout`` takes (w, method, layers, mode,
    negative, delta_t), validated when parsed, so a bad value stops the server before it starts. There is no
    executor flag: AC runs on the client (:class:`ACMerge`)."""


@dataclass
class SGACPolicyServerConfig(PolicyServerConfig):
    """LeRobot's ``PolicyServerConfig`` plus ``--sgac.*`` and ``--security.*``; the host defaults to 127.0.0.1
    (this machine only; a network host needs ``--security`` token and TLS, see :func:`~sgac_vla.deploy.secure.
    build_server`)."""

    host: str = "127.0.0.1"
    sgac: SGACServerOptions = field(default_factory=SGACServerOptions)
    security: SecurityOptions = field(default_factory=SecurityOptions)


class SGACPolicyServer(PolicyServer):
    """LeRobot's ``PolicyServer`` serving self-guided chunks with a per-client past.

    Args:
        config: server configuration (host, port, fps, ``sgac``).
        policy_loader: how to load the policy a client names; default: LeRobot's own (``from_pretrained``
            on the client's ``pretrained_name_or_path`` plus its processors).

    Every message is decoded with the allow-list codec (:func:`sgac_vla.deploy.wire.decode`) and, when a token
    is configured, every call must carry it; refusals end the call with a gRPC status and leave the server
    serving.

    Attributes:
        trace: one dict per chunk served: ``client``, ``timestep`` (of the observation), ``past_timestep``
            (of the client's previous observation, ``None`` at an episode start), ``lag_steps`` and
            ``guided``.
        timer: latency of each guided ``predict_action_chunk``.
        security: the ``--security.*`` options.
    """

    def __init__(self, config: SGACPolicyServerConfig, policy_loader: PolicyLoader | None = None) -> None:
        super().__init__(config)
        self.sgac = config.sgac
        self.security: SecurityOptions = getattr(config, "security", None) or SecurityOptions()
        self._token = self.security.resolved_token()
        self.policy_loader = policy_loader
        self.trace: list[dict[str, Any]] = []
        self.timer = ControlTimer(config.fps)
        self._lock = threading.Lock()
        self._sender = threading.local()
        self._active_client: str | None = None
        self._last_timestep: dict[str, int] = {}

    # ------------------------------------------------------------------ gRPC handlers
    def Ready(self, request: Any, context: Any) -> Any:  # noqa: N802 - gRPC name
        check_token(context, self._token)
        with self._lock:
            self._forget(context.peer())
        return super().Ready(request, context)

    def GetActions(self, request: Any, context: Any) -> Any:  # noqa: N802 - gRPC name
        check_token(context, self._token)
        return super().GetActions(request, context)

    def SendPolicyInstructions(self, request: Any, context: Any) -> Any:  # noqa: N802 - gRPC name
        check_token(context, self._token)
        if self.policy_loader is None and not self.running:
            from lerobot.transport import services_pb2  # type: ignore

            logger.warning("policy server: not running; ignoring policy instructions")
            return services_pb2.Empty()
        reply = self._load_with(self.policy_loader or self._lerobot_loader, request, context)
        if self.policy is not None and not isinstance(self.policy, SGACPolicy):
            try:
                self.policy = SGACPolicy(self.policy, SGACConfig(guidance=self.sgac.guidance_config()))
            except Exception:
                self.policy = None  # never serve the unguided policy under SG's name
                raise
            logger.info("policy server: guided %s", self.policy.describe())
        return reply

    def SendObservations(self, request_iterator: Any, context: Any) -> Any:  # noqa: N802 - gRPC name
        """LeRobot's handler with a bounded stream and the allow-list codec (no ``pickle.loads``)."""
        from lerobot.transport import services_pb2  # type: ignore

        check_token(context, self._token)
        self._sender.peer = context.peer() if context is not None else "unknown"
        try:
            try:
                data = receive_stream(request_iterator, self.security.max_message_bytes)
                if data is None or self.shutdown_event.is_set():
                    return services_pb2.Empty()
                observation = decode(data, "observation", self.security.max_message_bytes)
            except WireError as err:
                logger.warning("policy server: refused an observation from %s: %s", self._sender.peer, err)
                abort(context, err.status, f"observation refused: {err}")
            self.fps_tracker.calculate_fps_metrics(observation.get_timestamp())
            if not self._enqueue_observation(observation):
                logger.debug("observation #%s filtered out", observation.get_timestep())
            return services_pb2.Empty()
        finally:
            self._sender.peer = None

    # ------------------------------------------------------------------ internals
    def _lerobot_loader(self, specs: RemotePolicyConfig) -> tuple[Any, Any, Any]:
        """LeRobot's own loading (its ``SendPolicyInstructions``): the checkpoint the client names, on the device
        it asks for, with its processors."""
        from lerobot.async_inference.constants import SUPPORTED_POLICIES
        from lerobot.policies import get_policy_class, make_pre_post_processors

        if specs.policy_type not in SUPPORTED_POLICIES:
            raise ValueError(f"Policy type {specs.policy_type} not supported. Supported policies: {SUPPORTED_POLICIES}")
        policy = get_policy_class(specs.policy_type).from_pretrained(specs.pretrained_name_or_path)
        policy.to(specs.device)
        device = {"device": specs.device}
        pre, post = make_pre_post_processors(
            policy.config,
            pretrained_path=specs.pretrained_name_or_path,
            preprocessor_overrides={
                "device_processor": device,
                "rename_observations_processor": {"rename_map": specs.rename_map},
            },
            postprocessor_overrides={"device_processor": device},
        )
        return policy, pre, post

    def _load_with(self, loader: PolicyLoader, request: Any, context: Any = None) -> Any:
        """Decode the client's policy instructions with the allow-list codec and load the policy they name."""
        from lerobot.transport import services_pb2  # type: ignore

        try:
            specs = decode(request.data, "policy_config", self.security.max_message_bytes)
        except WireError as err:
            logger.warning("policy server: refused policy instructions: %s", err)
            abort(context, err.status, f"policy instructions refused: {err}")
        allowed = self.security.allowed_policies
        if allowed is not None and specs.pretrained_name_or_path not in allowed:
            abort(context, "PERMISSION_DENIED", f"policy {specs.pretrained_name_or_path!r} is not in "
                                                 f"--security.allowed_policies {allowed}")
        self.device = specs.device
        self.policy_type = specs.policy_type
        self.lerobot_features = specs.lerobot_features
        self.actions_per_chunk = specs.actions_per_chunk
        self.policy, self.preprocessor, self.postprocessor = loader(specs)
        return services_pb2.Empty()

    def _enqueue_observation(self, obs: TimedObservation) -> bool:
        obs.sgac_client = getattr(self._sender, "peer", None) or "unknown"  # type: ignore[attr-defined]
        return super()._enqueue_observation(obs)

    def _forget(self, client: str) -> None:
        """New episode for ``client``: its recorded past is dropped."""
        self._last_timestep.pop(client, None)
        if client == self._active_client and isinstance(self.policy, SGACPolicy):
            self.policy.reset()
        self._active_client = None if client == self._active_client else self._active_client

    def _predict_action_chunk(self, observation_t: TimedObservation) -> list[TimedAction]:
        client = getattr(observation_t, "sgac_client", "unknown")
        with self._lock:
            if client != self._active_client:
                if isinstance(self.policy, SGACPolicy):
                    self.policy.reset()
                self._active_client = client
                self._last_timestep.pop(client, None)
            past = self._last_timestep.get(client)
            timestep = observation_t.get_timestep()
            with self.timer.measure():
                actions = super()._predict_action_chunk(observation_t)
            trace = self.policy.guidance.trace
            guided = bool(trace) and chunk_was_guided(trace[-1])
            self.trace.append(
                {
                    "client": client,
                    "timestep": timestep,
                    "past_timestep": past,
                    "lag_steps": None if past is None else timestep - past,
                    "guided": guided,
                }
            )
            self._last_timestep[client] = timestep
            return actions


@dataclass
class ACMerge:
    """Adaptive-chunking merge of a timed action queue with an incoming chunk (client side).

    The merge is the executor's own rule in the paper's form (:meth:`AdaptiveChunkingRule.paper
    <sgac_vla.execution.rules.AdaptiveChunkingRule.paper>`, the one :class:`~sgac_vla.executors.AdaptiveChunking`
    and the harness run), on the plan aligned to the first timestep both the queue and the new chunk cover: the
    queued actions from there on are the row's plan, the new chunk's are the aligned chunk; the rule keeps the plan
    (and appends the new chunk's later timesteps) or replaces it. The shipped default's query schedule (every 2nd
    step) and blend have no counterpart here: the server decides when chunks come, and a kept queue is sent as
    queued.

    Args:
        tau: AC's threshold (cosine similarity ≥ ``tau`` keeps, the paper's 0.97 by default; ``math.inf`` always
            replaces).
        metric: ``"cos"``, ``"l1"`` or ``"l2"`` (see :class:`~sgac_vla.executors.ACRule`).

    Attributes:
        rule: the rule.
        trace: one dict per merge: ``timestep`` (first shared one, ``None`` if none), ``similarity`` (NaN if
            none) and ``replaced``.
    """

    tau: float = PAPER_TAU
    metric: Metric = "cos"
    trace: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.rule = AdaptiveChunkingRule.paper(tau=self.tau, metric=self.metric)

    def merge(self, queued: list[TimedAction], incoming: list[TimedAction], latest: int) -> list[TimedAction]:
        """The new queue: actions after timestep ``latest``, ordered by timestep."""
        current = {a.get_timestep(): a for a in queued if a.get_timestep() > latest}
        fresh = {a.get_timestep(): a for a in incoming if a.get_timestep() > latest}
        shared = sorted(set(current) & set(fresh))
        if not shared:  # nothing to compare: the new chunk's timesteps join the queue
            self.trace.append({"timestep": None, "similarity": math.nan, "replaced": True})
            merged = {**current, **fresh}
            return [merged[t] for t in sorted(merged)]
        first = shared[0]
        before = [current[t] for t in sorted(current) if t < first]
        plan = [current[t] for t in sorted(current) if t >= first]
        new = [fresh[t] for t in sorted(fresh) if t >= first]
        row = RowState(plan=torch.stack([a.get_action().double().reshape(-1) for a in plan]), fresh=False)
        result = self.rule.merge(row, torch.stack([a.get_action().double().reshape(-1) for a in new]))
        take = 0 if result.replanned else len(plan)  # the rule's plan is plan[:take] ⧺ new[take:]
        self.trace.append({"timestep": first, "similarity": result.similarity, "replaced": result.replanned})
        return before + plan[:take] + new[take:]


class SGACRobotClient(SafeActionReceiver, RobotClient):
    """LeRobot's ``RobotClient`` with AC merging, an action clamp and control timing; the action chunks it receives
    are decoded with the allow-list codec (a chunk that is not one is dropped and counted in ``refused_chunks``).

    Args:
        config: LeRobot's client configuration.
        tau: AC threshold (cosine similarity).
        bounds: clamp bounds in robot units (``None``: no clamp); see
            :class:`~sgac_vla.deploy.safety.ActionBounds`.
        security: token, TLS root certificate and size limit (``None``: plaintext, the token from
            ``SGAC_POLICY_TOKEN`` if set, 64 MiB).

    Attributes:
        ac: the merge rule and its trace.
        clamp: the clamp and its counters.
        timer: one tick per action sent.
    """

    def __init__(
        self,
        config: RobotClientConfig,
        *,
        tau: float = PAPER_TAU,
        bounds: ActionBounds | None = None,
        security: ClientSecurity | None = None,
    ) -> None:
        super().__init__(config)
        self.security = security or ClientSecurity()
        self._max_message_bytes = self.security.max_message_bytes
        from lerobot.transport.utils import grpc_channel_options

        options = grpc_channel_options(initial_backoff=f"{config.environment_dt:.4f}s")
        self._use_channel(client_channel(self.server_address, self.security, options))  # TLS, token, limit
        self.ac = ACMerge(tau=tau)
        self.clamp = ActionClamp(bounds=bounds)
        self.timer = ControlTimer(config.fps)

    def _aggregate_action_queues(self, incoming_actions: list[TimedAction], aggregate_fn: Any = None) -> None:
        from queue import Queue

        with self.latest_action_lock:
            latest = self.latest_action
        with self.action_queue_lock:
            queued = list(self.action_queue.queue)
        merged = self.ac.merge(queued, incoming_actions, latest)
        future: Queue[TimedAction] = Queue()
        for action in merged:
            future.put(action)
        with self.action_queue_lock:
            self.action_queue = future

    def _action_tensor_to_action_dict(self, action_tensor: torch.Tensor) -> dict[str, float]:
        action = super()._action_tensor_to_action_dict(action_tensor)
        clamped = self.clamp.clamp_dict(action)
        self.timer.tick()
        return clamped


@draccus.wrap()
def serve(cfg: SGACPolicyServerConfig) -> None:
    """``python -m sgac_vla.deploy.async_server``: LeRobot's ``serve`` with :class:`SGACPolicyServer`, the
    ``--security.*`` options (token, TLS, size limit) and a local default bind."""
    policy_server = SGACPolicyServer(cfg)
    try:
        server, _ = build_server(policy_server, cfg.host, cfg.port, cfg.security)
    except ValueError as exc:
        raise SystemExit(f"sgac-policy-server: {exc}") from None
    logger.info(
        "SGAC policy server on %s:%s (w=%s, %s, %s)", cfg.host, cfg.port, cfg.sgac.w,
        "TLS" if cfg.security.tls else "plaintext", "token required" if policy_server._token else "no token",
    )
    server.start()
    server.wait_for_termination()


if __name__ == "__main__":
    serve()
