"""Remote inference on LeRobot 0.7's own protocol (``lerobot.remote_inference``: Zenoh + its msgpack codec), with
self-guidance on the policy side and the library's executors on the robot side.

**Policy side** (``sgac-policy-server``, :func:`main`): LeRobot's ``lerobot-policy-server`` with one more flag
group, ``--sgac.*`` (:class:`~sgac_vla.deploy.flags.GuidanceFlags`)::

    sgac-policy-server --deployment=so101 --model.repo_or_path=DIR --semantics=... --features=... \\
        --zenoh.listen_endpoints='["tcp/0.0.0.0:7447"]' --sgac.w=1.0 --sgac.delta_t=1

The deployment is loaded exactly as LeRobot loads it (:func:`lerobot.remote_inference.load_deployment`: the
operator owns the checkpoint, a client cannot name one), then :func:`sgac_vla.apply_self_guidance` guides the
runner's policy in place and LeRobot's ``SessionWorker`` + ``PolicyServer`` serve it. SG's past s_{t−Δt} is the
observation of the request Δt requests earlier in the same session: every request reaches the policy through
``predict_action_chunk``, which the guidance records. ``SessionWorker`` admits a session with
``runner.reset(full=True)`` → ``policy.reset()``, which the guidance chains to its own reset, so a new session's
first chunk is unguided (it has no past); the client's episode ``reset`` control does the same. A motion
``invalidate`` (pause, instruction hold) calls ``runner.reset(full=False)`` and keeps the past, as LeRobot keeps
planner memory. At ``w = 0`` every call takes the unguided path: the chunks are bit-identical to LeRobot's own
server. The guidance is removed in a ``finally`` when serving ends. The advertised artifact identity is LeRobot's
hashed together with the ``--sgac.*`` settings, so a client pinning ``--inference.expected_artifact`` notices a
change of guidance.

**Robot side** (``lerobot-rollout --inference.type=sgac_remote --inference.executor=ac ...``,
:class:`SGACRemoteInferenceConfig`): LeRobot's :class:`~lerobot.remote_inference.RemoteInferenceEngine` with its
runtime replaced by :class:`DriverChunkRuntime`. LeRobot keeps everything but the merge: the worker, request
deadlines, holds, starvation grace, provenance, per-tick dispatch permission and the ``ActionQueue``. The library's
:class:`~sgac_vla.execution.driver.ChunkDriver` (the rule of ``--inference.executor``) decides *when* to ask and
*how* an arriving chunk merges:

* ``should_request``: LeRobot's permission checks (healthy, active, not held, nothing pending), then the driver's
  ``wants()`` given k̂ = max(largest measured delay, ⌈turnaround / Δ⌉) (LeRobot's own playback threshold is not
  used; an aligned instruction change still asks at once, as LeRobot does);
* ``accept``: LeRobot's validation (finite values, shapes, execution slice, generation, task version, source age),
  then the chunk goes to ``driver.deliver(..., steps_ago=k)`` where k = actions committed since the request's
  observation was captured (queue cursor at arrival − the observation's anchored cursor): the chunk's first k
  actions are stale and dropped, its call is recorded with delay k, its actions are dated to that observation. A
  chunk with k ≥ H is refused (LeRobot's "no usable aligned suffix"). The driver's resulting plan replaces the
  queue's uncommitted future (``queue.replace_future(plan, provenance, snapshot=...)``): actions the rule kept
  keep their provenance, every other (new or blended) action carries the new chunk's;
* ``pop``: LeRobot commits the queue's head; the driver then acts once (``driver.act()``) and the two actions
  must be equal.

Invariants (checked at every merge and every commit; a violation is a latched fault, so motion stops): the driver
has acted exactly as often as LeRobot's queue has committed since the last invalidation, and the driver's plan *is*
the queue's uncommitted future, bit for bit. Every invalidation (pause, reset, hold, starvation, fault) clears the
queue and resets the driver's row: no plan, no call in flight. The driver never runs its idle action: an empty
queue is LeRobot's starvation wait. Non-finite actions are never dispatched (LeRobot refuses such a chunk with a
fault; a non-finite plan action faults before it leaves ``pop``). BID is not offered: it needs N samples per call,
which this protocol does not carry.

:func:`bind_remote_engine` makes ``lerobot.rollout``'s remote context build :class:`SGACRemoteInferenceEngine`
for an :class:`SGACRemoteInferenceConfig` (and LeRobot's engine otherwise).

No ``from __future__ import annotations``: draccus parses :class:`SGACServerConfig` and
:class:`SGACRemoteInferenceConfig` and needs their annotations as objects.
"""

import hashlib
import json
import logging
import math
import signal
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar, cast

import torch
from lerobot import __version__
from lerobot.configs import parser
from lerobot.inference import (
    ActionProvenance,
    ChunkRequest,
    ChunkRuntime,
    ExecutionMode,
    InferenceEngineConfig,
    PolicyRunner,
    RemoteInferenceConfig,
)
from lerobot.remote_inference import (
    PROTOCOL_VERSION,
    PolicyServer,
    RemoteClient,
    RemoteInferenceEngine,
    ServerConfig,
    SessionWorker,
    load_deployment,
)
from lerobot.transport import ZenohTransport
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.utils import init_logging
from torch import Tensor

from sgac_vla.adapters import apply_self_guidance
from sgac_vla.composition import ExecutorConfig
from sgac_vla.deploy.flags import ExecutorFlags, GuidanceFlags
from sgac_vla.deploy.guard import GuardFlags
from sgac_vla.execution.driver import ChunkDriver
from sgac_vla.execution.latency import Latency
from sgac_vla.handle import GuidanceHandle

__all__ = [
    "DriverChunkRuntime",
    "MergeRecord",
    "PolicyService",
    "SGACRemoteInferenceConfig",
    "SGACRemoteInferenceEngine",
    "SGACServerConfig",
    "bind_remote_engine",
    "build_service",
    "guided_identity",
    "main",
    "serve",
]

logger = logging.getLogger(__name__)

TRACE_LIMIT = 10_000
"""Steps (and calls) of the driver's trace kept on a long rollout; older ones are dropped."""


# ====================================================================================================== policy side
@dataclass
class SGACServerConfig(ServerConfig):
    """LeRobot's ``ServerConfig`` (``--deployment``, ``--model.*``, ``--execution.*``, ``--zenoh.*``,
    ``--features``...) plus the ``--sgac.*`` guidance flags (:class:`~sgac_vla.deploy.flags.GuidanceFlags`) and the
    ``--guard.*`` inbound decode limits (:class:`~sgac_vla.deploy.guard.GuardFlags`: derived from the deployment by
    default)."""

    sgac: GuidanceFlags = field(default_factory=GuidanceFlags)
    guard: GuardFlags = field(default_factory=GuardFlags)


def guided_identity(identity: str, flags: GuidanceFlags) -> str:
    """LeRobot's artifact identity hashed together with the guidance settings (``"sha256:<hex>"``)."""
    digest = hashlib.sha256(identity.encode())
    digest.update(json.dumps({"sgac": asdict(flags)}, sort_keys=True, default=str).encode())
    return "sha256:" + digest.hexdigest()


@dataclass
class PolicyService:
    """One guided deployment ready to serve: LeRobot's runner, worker and server, and the guidance handle.

    Attributes:
        config: what was served.
        runner: LeRobot's ``PolicyRunner`` (its ``policy`` is guided while :attr:`guidance` is set).
        identity: the advertised artifact identity (:func:`guided_identity`).
        guidance: the live guidance handle; ``None`` once removed.
        worker: LeRobot's ``SessionWorker`` (its thread already runs).
        server: LeRobot's ``PolicyServer`` (``serve`` blocks until :meth:`stop`).
    """

    config: SGACServerConfig
    runner: PolicyRunner
    identity: str
    guidance: GuidanceHandle | None
    worker: SessionWorker
    server: PolicyServer

    def serve(self) -> None:
        """Serve until :meth:`stop`; the guidance is removed when serving ends, however it ends."""
        try:
            self.server.serve()
        finally:
            self.remove_guidance()

    def stop(self, reason: str = "stop requested") -> None:
        """Ask the serving loop to close its endpoints and the worker (callable from any thread)."""
        self.server.stop(reason=reason)

    def remove_guidance(self) -> None:
        """Undo the guidance: the loaded policy is exactly as LeRobot loaded it; idempotent."""
        if self.guidance is not None:
            self.guidance.remove()
            self.guidance = None


def build_service(cfg: SGACServerConfig) -> PolicyService:
    """Load and warm the deployment as LeRobot does, guide its policy, and build LeRobot's worker and server.

    Raises:
        ValueError: a bad ``--sgac.*`` flag (named), or anything LeRobot's loader refuses.
        TypeError: a policy no guidance adapter supports.
    """
    guidance = cfg.sgac.guidance_config()
    runner, identity = load_deployment(cfg)
    handle = apply_self_guidance(runner.policy, **guidance.adapter_kwargs())
    try:
        identity = guided_identity(identity, cfg.sgac)
        worker = SessionWorker(
            runner,
            deployment=cfg.deployment,
            artifact_identity=identity,
            semantics=cfg.semantics,
            action_deadline_s=cfg.execution.action_deadline_s,
            language_deadline_s=cfg.language.deadline_s,
            idle_timeout_s=cfg.execution.idle_timeout_s,
            max_input_chars=cfg.language.max_input_chars,
            max_output_chars=cfg.language.max_output_chars,
        )
        transport = cfg.guard.transport(
            ZenohTransport(cfg.zenoh), runner.capabilities, max_input_chars=cfg.language.max_input_chars
        )
        server = PolicyServer(worker, transport)  # type: ignore[arg-type]  # a GuardedTransport forwards every call
    except BaseException:
        handle.remove()
        raise
    return PolicyService(cfg, runner, identity, handle, worker, server)


@parser.wrap()
def serve(cfg: SGACServerConfig) -> None:
    """Serve the configured deployment, self-guided, until an operator terminates the process."""
    init_logging(console_level=cfg.log_level)
    logger.info("SGAC policy server lerobot_version=%s protocol=%s", __version__, PROTOCOL_VERSION)
    logger.info(
        "Loading deployment=%s model=%s revision=%s device=%s guidance=%s",
        cfg.deployment,
        cfg.model.repo_or_path,
        cfg.model.revision or "default",
        cfg.model.device,
        asdict(cfg.sgac),
    )
    service = build_service(cfg)
    logger.info(
        "Deployment warmed and guided: name=%s instance=%s modes=%s horizon=%d actions guidance=%r",
        cfg.deployment,
        service.worker.instance_id,
        ",".join(mode.value for mode in service.runner.capabilities.modes),
        service.runner.capabilities.execution_steps,
        service.guidance,
    )
    previous = {
        sig: signal.signal(sig, lambda signum, _: service.stop(reason=signal.Signals(signum).name))
        for sig in (signal.SIGTERM, signal.SIGINT)
    }
    try:
        service.serve()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main() -> None:
    """Console entry point ``sgac-policy-server``: register LeRobot plugins, parse the flags, serve."""
    register_third_party_plugins()
    cast(Callable[[], None], serve)()


# ======================================================================================================= robot side
@dataclass
class SGACRemoteInferenceConfig(RemoteInferenceConfig, ExecutorFlags):
    """``--inference.type=sgac_remote``: LeRobot's remote inference (every ``--inference.*`` flag of ``remote``)
    whose arriving chunks merge through the library's executor (:class:`DriverChunkRuntime`).

    Attributes:
        executor: ``"ac"`` (default), ``"cl"``, ``"ol"`` or ``"ema"``.
        ac_rule: ``"default"`` (AC's shipped rule: a query every 2nd step, blended with λ = 0.5) or ``"paper"``
            (a query every step, keep while cos ≥ 0.97 and append, else replace); the flags below override it.
        tau: AC's threshold; ``None``: the rule's.
        metric: AC's similarity ``"cos"``, ``"l1"`` or ``"l2"``; ``None``: the rule's (``cos``).
        period: control steps between AC's queries; ``None``: the rule's.
        h: actions per chunk for ``executor="ol"`` (required there, ≤ the deployment's chunk length H; OL asks
            early, when its plan holds at most the expected delay's worth of actions).
        lam: EMA's weight of the old plan; ``None``: the rule's (0.5).

    ``mode`` must be ``chunk`` and ``chunk_merge`` ``auto`` / ``aligned`` (the observation anchor is what measures
    each chunk's delay); LeRobot's blend settings do not apply (the rule merges). ``refill_seconds`` only feeds
    LeRobot's warnings: the rule decides when to ask.

    Raises:
        ValueError: a bad flag, named (``--inference.executor=ol needs --inference.h``).
    """

    flag_prefix: ClassVar[str] = "--inference."

    metric: str | None = None
    lam: float | None = None

    def __post_init__(self) -> None:
        RemoteInferenceConfig.__post_init__(self)
        p = self.flag_prefix
        if self.mode != ExecutionMode.CHUNK.value:
            raise ValueError(f"{p}type=sgac_remote merges plain chunks: {p}mode must be 'chunk', got {self.mode!r}")
        if self.chunk_merge != "aligned":
            raise ValueError(
                f"{p}type=sgac_remote needs {p}chunk_merge=aligned (or auto): the observation anchor measures each "
                f"chunk's delay; got {self.chunk_merge!r}"
            )
        if self.blend_steps or self.blend_components:
            raise ValueError(
                f"{p}type=sgac_remote merges with {p}executor's rule: drop {p}blend_steps={self.blend_steps} / "
                f"{p}blend_components={self.blend_components} (use {p}executor=ema or the default AC to blend)"
            )
        ExecutorFlags.__post_init__(self)


if __name__ != "__main__":  # ``python -m`` runs this body twice (as __main__, then imported): register once
    InferenceEngineConfig.register_subclass("sgac_remote")(SGACRemoteInferenceConfig)


@dataclass(frozen=True)
class MergeRecord:
    """One arriving chunk and what the rule made of it (:attr:`DriverChunkRuntime.merges`).

    Attributes:
        step: the driver's control step at arrival (actions executed since its start).
        cursor: LeRobot's queue cursor at arrival (actions committed since the last invalidation).
        delay_steps: k: actions committed between the request's observation and the arrival (stale, dropped).
        turnaround_s: request submission to arrival, client seconds.
        source_age_s: the request's observation capture to arrival, client seconds (k actions ran in this time).
        chunk: ``(H, D)`` the chunk as it arrived (canonical actions, the execution slice).
        before: ``(T, D)`` the plan (= the queue's future) before the merge, ``None`` without one.
        after: ``(T', D)`` the plan after it.
        replanned: the rule replaced the plan.
        similarity: AC's similarity of plan and chunk (NaN where not measured).
        kept: the first ``kept`` planned actions are the old plan's (they keep their provenance).
    """

    step: int
    cursor: int
    delay_steps: int
    turnaround_s: float
    source_age_s: float
    chunk: Tensor
    before: Tensor | None
    after: Tensor
    replanned: bool
    similarity: float
    kept: int


_RUNTIME_SETTINGS = {
    "mode": "mode",
    "action_interval": "interval",
    "refill_seconds": "refill_seconds",
    "max_observation_age_s": "max_age",
    "action_timeout_s": "action_timeout",
    "startup_timeout_s": "startup_timeout",
    "action_starvation_grace_s": "starvation_grace",
    "training_max_delay": "training_max_delay",
    "chunk_merge": "chunk_merge",
    "blend_steps": "blend_steps",
    "blend_weight": "blend_weight",
    "blend_indices": "blend_indices",
    "clock": "clock",
}
"""``ChunkRuntime`` constructor argument → the attribute that holds it."""


class DriverChunkRuntime(ChunkRuntime):
    """LeRobot's ``ChunkRuntime`` (aligned plain chunks) whose merges and request timing come from a
    :class:`~sgac_vla.execution.driver.ChunkDriver` (the module docstring's robot side).

    Args:
        executor: the library's executor (its rule; BID and AC's probe / confirm are refused: one chunk per call).
        horizon: H, actions per arriving chunk (the deployment's execution slice).
        **runtime: ``ChunkRuntime``'s keyword arguments (``action_interval`` Δ in seconds, deadlines...);
            ``mode`` must be ``chunk``, ``chunk_merge`` ``aligned`` and ``blend_steps`` 0.

    Attributes:
        driver: the driver (one row); its ``trace`` / ``calls`` cover the last :data:`TRACE_LIMIT` steps.
        executor: its configuration.
        merges: the last 256 :class:`MergeRecord` s.
        dispatched: actions committed (queue pop + driver act) since construction.
        lockstep_checks: lockstep checks passed (each merge and each commit).

    Raises:
        ValueError: settings the driver cannot honour (named), or a rule that does not fit H.
    """

    def __init__(self, executor: ExecutorConfig, *, horizon: int, **runtime: Any) -> None:
        mode = ExecutionMode(runtime.setdefault("mode", ExecutionMode.CHUNK))
        merge = runtime.setdefault("chunk_merge", "aligned")
        if mode is not ExecutionMode.CHUNK or merge != "aligned" or runtime.get("blend_steps", 0):
            raise ValueError(
                "DriverChunkRuntime merges plain chunks itself: it needs mode=chunk, chunk_merge=aligned and no "
                f"blend_steps, got mode={mode.value}, chunk_merge={merge}, blend_steps={runtime.get('blend_steps', 0)}"
            )
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon (actions per chunk) must be an int >= 1, got {horizon!r}")
        rule = executor.rule()
        if rule.sampled or rule.requests or getattr(rule, "probe", None) is not None:
            raise ValueError(
                f"executor {executor.name} ({rule.describe()}) needs several samples or extra arguments per call; "
                "the remote protocol returns one chunk per observation"
            )
        super().__init__(**runtime)
        schedule = {"prefetch": True} if executor.name == "ol" and executor.resolved()["h"] >= 2 else {}
        self.executor = executor
        self.driver: ChunkDriver = executor.driver(
            latency=Latency(model="measured", period_ms=self.interval * 1000.0), horizon=horizon, **schedule
        )
        self.merges: deque[MergeRecord] = deque(maxlen=256)
        self.dispatched = 0
        self.lockstep_checks = 0
        self._base_step = 0  # the driver's step at the last invalidation (queue cursor 0)

    @classmethod
    def replacing(cls, runtime: ChunkRuntime, executor: ExecutorConfig, *, horizon: int) -> "DriverChunkRuntime":
        """A driver runtime with exactly the settings of LeRobot's ``runtime`` (what its engine built)."""
        settings = {arg: getattr(runtime, attr) for arg, attr in _RUNTIME_SETTINGS.items()}
        return cls(executor, horizon=horizon, **settings)

    # ------------------------------------------------------------------------------------------ driver clock
    @property
    def driver_step(self) -> int:
        """Actions the driver executed since its start (its control step)."""
        trace = self.driver.trace
        return trace[-1].step + 1 if trace else 0

    def expected_delay_steps(self) -> int:
        """k̂: the largest measured delay (actions committed during a call), or ⌈turnaround / Δ⌉ if larger (a
        call that ran while the queue was empty measured k = 0 but still takes that long)."""
        turnaround = math.ceil(self.turnaround / self.interval - 1e-9) if self.turnaround > 0 else 0
        return max(self.driver.expected_delay(), turnaround)

    def lockstep_error(self) -> str | None:
        """Why the driver and LeRobot's queue are not in lockstep, or ``None`` (see the module docstring)."""
        with self.lock:
            return self._lockstep_error(self.queue.snapshot())

    def _lockstep_error(self, snapshot: Any) -> str | None:
        executed = self.driver_step - self._base_step
        if executed != snapshot.cursor:
            return f"the driver executed {executed} actions, LeRobot's queue committed {snapshot.cursor}"
        plan = self.driver.plan(0)
        future = snapshot.canonical_actions
        planned = 0 if plan is None else int(plan.shape[0])
        queued = 0 if future is None else int(future.shape[0])
        if planned != queued or (planned and not torch.equal(plan, future)):
            return f"the driver plans {planned} actions, LeRobot's queue holds {queued} different ones"
        self.lockstep_checks += 1
        return None

    def _reset_driver(self) -> None:
        if self.driver.batch_size is not None:
            self.driver.reset([0])  # the row's plan and call go; the step counter and trace stay
        self._base_step = self.driver_step

    def _trim_trace(self) -> None:
        for log in (self.driver.trace, self.driver.calls):
            if len(log) > TRACE_LIMIT:
                del log[: len(log) - TRACE_LIMIT // 2]

    # ------------------------------------------------------------------------------------ LeRobot's runtime
    def invalidate(self, *, held: bool = False, preserve_starvation: bool = False) -> int:
        """LeRobot's invalidation (queue cleared, generation advanced), and the driver's row reset with it."""
        with self.lock:
            generation = super().invalidate(held=held, preserve_starvation=preserve_starvation)
            self._reset_driver()
            return generation

    def should_request(self, *, task_version: int | None = None) -> bool:
        """LeRobot's permission checks, then the driver's ``wants()`` (an aligned instruction change asks at once)."""
        with self.lock:
            self.check_deadlines()
            if self.failure or not self.active or self.held or self.pending is not None:
                return False
            if task_version is not None and self._last_anchor is not None and task_version != self._last_anchor[2]:
                return True
            wants = self.driver.wants(self.expected_delay_steps())
            return wants is None or bool(wants[0])

    def _accept_aligned(
        self, request: ChunkRequest, actions: Tensor, provenance: ActionProvenance, now: float
    ) -> bool:
        """The merge of a chunk LeRobot's ``accept`` validated: through the driver, into the queue's future.

        Args:
            request: the request (its observation carries the anchored cursor).
            actions: ``(H, D)`` finite canonical actions (the execution slice).
            provenance: the chunk's provenance (request, generation, capture time, task).
            now: the arrival, client monotonic seconds.
        """
        snapshot = self.queue.snapshot()
        anchor = request.observation.action_cursor
        if anchor is None or request.observation.execution_generation != self.generation:
            self.fault("Aligned result lacks its observation commitment anchor")
            return False
        stale = snapshot.cursor - anchor
        self.last_accept["trimmed_actions"] = stale
        if stale < 0 or stale >= len(actions):
            self.last_accept["rejection"] = "no usable aligned suffix"
            return False
        error = self._lockstep_error(snapshot)
        if error is not None:
            self.fault(f"SGAC driver and LeRobot's action queue diverged before a merge: {error}")
            return False
        before = self.driver.plan(0)
        turnaround = now - request.submitted_at
        try:
            merge = self.driver.deliver(None, actions[None], latency_ms=turnaround * 1000.0, steps_ago=stale)[0]
        except ValueError as err:
            self.fault(f"SGAC driver refused the chunk: {err}")
            return False
        plan = self.driver.plan(0)
        assert plan is not None
        kept = min(merge.kept, len(snapshot.provenance))
        sources = [*snapshot.provenance[:kept], *([provenance] * (int(plan.shape[0]) - kept))]
        if not self.queue.replace_future(plan, sources, snapshot=snapshot):
            self.fault("SGAC driver merged a chunk LeRobot's queue could not take (its cursor moved)")
            return False
        self.merges.append(
            MergeRecord(
                step=self.driver_step,
                cursor=snapshot.cursor,
                delay_steps=stale,
                turnaround_s=turnaround,
                source_age_s=now - request.observation.capture_time,
                chunk=actions.clone(),
                before=None if before is None else before.clone(),
                after=plan.clone(),
                replanned=merge.replanned,
                similarity=merge.similarity,
                kept=kept,
            )
        )
        self.last_accept.update(
            accepted=True,
            usable_actions=int(plan.shape[0]),
            overlap_steps=0 if before is None else min(int(before.shape[0]), len(actions) - stale),
            delay_steps=stale,
            replanned=merge.replanned,
            kept_actions=kept,
        )
        error = self._lockstep_error(self.queue.snapshot())
        if error is not None:
            self.fault(f"SGAC driver and LeRobot's action queue diverged after a merge: {error}")
            return False
        return True

    def pop(self) -> tuple[Tensor, ActionProvenance] | None:
        """LeRobot's commit of the queue's head; the driver acts in lockstep and must produce the same action."""
        with self.lock:
            before = self.queue.snapshot()
            error = self._lockstep_error(before)
            if error is not None:
                self.fault(f"SGAC driver and LeRobot's action queue diverged before a commit: {error}")
                return None
            item = super().pop()
            after = self.queue.snapshot()
            if after.generation != before.generation or after.cursor != before.cursor + 1:
                return item  # nothing committed, or a fault revoked it (the invalidation reset the driver)
            planned = self.driver.act()[0]
            self.dispatched += 1
            self._trim_trace()
            if item is None:
                return None
            action = item[0]
            if not torch.equal(planned.to(action.dtype), action):
                self.fault("SGAC driver and LeRobot's action queue diverged: they committed different actions")
                return None
            if not bool(torch.isfinite(action).all()):
                self.fault("Non-finite action refused before dispatch")
                return None
            error = self._lockstep_error(after)
            if error is not None:
                self.fault(f"SGAC driver and LeRobot's action queue diverged after a commit: {error}")
                return None
            return item


class SGACRemoteInferenceEngine(RemoteInferenceEngine):
    """LeRobot's remote engine whose runtime is a :class:`DriverChunkRuntime` (same settings, same lifecycle).

    Args: those of :class:`~lerobot.remote_inference.RemoteInferenceEngine`; ``config`` must be an
    :class:`SGACRemoteInferenceConfig`.

    Raises:
        TypeError: another config.
        ValueError: the executor does not fit the deployment's chunk length (named flags).
    """

    def __init__(self, client: RemoteClient, config: SGACRemoteInferenceConfig, **kwargs: Any) -> None:
        if not isinstance(config, SGACRemoteInferenceConfig):
            raise TypeError(
                f"SGACRemoteInferenceEngine needs an SGACRemoteInferenceConfig, got {type(config).__name__}"
            )
        super().__init__(client, config, **kwargs)
        executor = config.executor_config()
        horizon = client.capabilities.execution_steps
        try:
            executor.check_horizon(horizon)
        except ValueError as err:
            raise ValueError(
                f"{config.flag_prefix}executor={executor.name}: {err} (deployment {config.deployment!r} sends "
                f"chunks of H={horizon} actions)"
            ) from None
        self.runtime = DriverChunkRuntime.replacing(self.runtime, executor, horizon=horizon)
        self.latency = self.runtime.latency
        # LeRobot's "aligned refill covers the horizon" warning is about its playback threshold, which the rule
        # replaces here; its observation-age warning still applies.
        self._refill_horizon_warned = True
        logger.info("SGAC remote execution: %s over chunks of H=%d", self.driver.describe(), horizon)

    @property
    def driver(self) -> ChunkDriver:
        """The library's driver that merges the arriving chunks."""
        return cast(DriverChunkRuntime, self.runtime).driver


class _RemoteEngineFactory:
    """What ``lerobot.rollout.context`` calls as ``RemoteInferenceEngine(...)`` once :func:`bind_remote_engine` ran:
    :class:`SGACRemoteInferenceEngine` for an :class:`SGACRemoteInferenceConfig`, ``previous`` otherwise."""

    def __init__(self, previous: Callable[..., Any]) -> None:
        self.previous = previous

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        config = kwargs.get("config", args[1] if len(args) > 1 else None)
        if isinstance(config, SGACRemoteInferenceConfig):
            return SGACRemoteInferenceEngine(*args, **kwargs)
        return self.previous(*args, **kwargs)


def bind_remote_engine() -> Callable[..., Any]:
    """Make ``lerobot.rollout.context.build_remote_rollout_context`` build :class:`SGACRemoteInferenceEngine` when
    ``cfg.inference`` is an :class:`SGACRemoteInferenceConfig` (LeRobot's engine otherwise). Idempotent; returns
    the factory now bound."""
    import lerobot.rollout.context as context

    current = context.RemoteInferenceEngine
    if isinstance(current, _RemoteEngineFactory):
        return current
    factory = _RemoteEngineFactory(current)
    context.RemoteInferenceEngine = factory  # type: ignore[misc, assignment]
    return factory


if __name__ == "__main__":
    from sgac_vla.deploy import remote  # the importable module, whose configs are the registered ones

    remote.main()
