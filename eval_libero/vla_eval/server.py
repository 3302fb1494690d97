"""A vla-eval model server for the harness's policies and methods: :class:`SGACModelServer`.

It serves one policy (a LeRobot checkpoint directory or a built-in one: ``default``, ``moving``, ``camera``,
``pusht``) under one method of the harness's vocabulary (:func:`eval_libero.run.arms.method_spec`: ``sg+ac``,
``ac``, ``sg``, ``ol``, ``cl``, ``ema``, ``bid``, ``ag``, ``rtc``) with its parameters, configured as vla-eval's
servers are (``args:`` of a server YAML, ``--args.<key>`` on the command line)::

    python -m eval_libero.vla_eval.server --port 8000 --args.policy default --args.method sg+ac --args.w 1.0

The executor runs here, not in vla-eval's chunk buffer: each session's episode has its own
:class:`~eval_libero.run.loop.ExternalRow` — the harness's episode loop for one row, with its
:class:`~sgac_vla.execution.ChunkDriver` from :func:`~eval_libero.run.arms.arm_driver` — built at
``EPISODE_START`` and dropped at ``EPISODE_END``. Every observation gives one action: the row observes it (the
policy's history and a live guidance handle record it), calls the model when the rule wants a chunk (guided under
``sg`` / ``sg+ac``), merges the chunk by the rule (AC's comparison, EMA's blend, BID's selection) and returns the
plan's head as ``{"actions": (D,), "queried": bool, "replanned": bool, "model_calls": int, "replans": int}``
(this step's call and replan, and the episode's counts so far: in live mode the benchmark applies only the newest
action per tick, so the counts survive where a step's flags are overwritten). The episode's sampler is seeded with the
observation's ``episode_seed`` (:class:`~eval_libero.vla_eval.benchmark.MovingTargetBenchmark` sends it; else the
task's ``episode_idx``), as ``sgac-eval`` seeds it, so a synchronous vla-eval run gives ``sgac-eval``'s actions.

Modes: in vla-eval's ``sync`` mode the world waits for every action. In ``live`` mode the benchmark steps on the
wall clock and sends an observation per tick; this server still answers each observation in turn (a call blocks
the session while the ticks it spans queue up; their answers come from the plan, and the benchmark applies the
newest action per tick, its hold on ticks without one), so the driver's step count stays the benchmark's.

Invariants: arguments are checked in the constructor, before the model loads (a ``ValueError`` naming
``args.<key>`` and the value); a guided method's guidance is on the model only while one of its episodes runs,
and one guided episode runs at a time (the guidance records one row's past).
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from vla_eval.model_servers.base import SessionContext
from vla_eval.model_servers.predict import PredictModelServer
from vla_eval.specs import DimSpec

from eval_libero.benchmarks.base import benchmark_of_convention
from eval_libero.methods import Method, method_spec
from eval_libero.policies import PolicySource, ScriptedSource, resolve_policy
from eval_libero.run.arms import check_methods
from eval_libero.run.loop import ExternalRow
from eval_libero.run.planning import EnvSettings, Episode
from eval_libero.sim.conventions import LEROBOT_CONVENTIONS
from eval_libero.vla_eval.benchmark import action_spec

__all__ = ["FLAT_PARAMS", "SGACModelServer", "main"]

logger = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
"""Where the server listens when neither the command line nor its YAML names a host: loopback. vla-eval's protocol
has no authentication and its server reads messages of any size (SECURITY.md); serve another machine only on a
network you trust, with ``--host`` / ``--address``."""

FLAT_PARAMS: tuple[str, ...] = ("w", "kind", "layers", "executor")
"""Method parameters the server takes as arguments of their own (the others go in ``params``)."""


def _method(method: str, flat: Mapping[str, Any], params: Mapping[str, Any] | None, source: PolicySource) -> Method:
    """The method spec of the server's arguments; ``ValueError`` naming ``args.<key>``."""
    if not isinstance(method, str):
        raise ValueError(f"args.method must be a method name, got {method!r}")
    if params is not None and not isinstance(params, Mapping):
        raise ValueError(f"args.params must be a mapping of method parameters, got {params!r}")
    overrides = dict(params or {})
    for key, value in flat.items():
        if value is None:
            continue
        if key in overrides:
            raise ValueError(f"args.{key} and args.params.{key} both set the method's {key!r}; give it once")
        overrides[key] = value
    try:
        spec = method_spec(method, overrides, n_action_steps=source.n_action_steps())
    except ValueError as exc:
        text = str(exc)
        bad = next((k for k in overrides if f"{k!r}" in text), None)  # "has no parameter 'k'"
        if bad is None:  # a value out of range: the message names the parameter as a word
            bad = next((k for k in overrides if re.search(rf"(?<![\w.+-]){re.escape(k)}\b", text)), None)
        where = "args.method" if bad is None else f"args.{bad}" if bad in flat else f"args.params.{bad}"
        raise ValueError(f"{where}: {exc}") from None
    try:
        check_methods([spec], source)
    except ValueError as exc:
        raise ValueError(f"args.method {method!r}: {exc}") from None
    return spec


class SGACModelServer(PredictModelServer):
    """Serves a policy under one of the harness's methods (see the module docstring).

    Args:
        policy: ``default``, ``moving``, ``camera``, ``pusht`` or a LeRobot checkpoint directory.
        method: the method (``sg+ac``, ``ac``, ``sg``, ``ol``, ``cl``, ``ema``, ``bid``, ``ag``, ``rtc``).
        w: self-guidance weight of ``sg`` / ``sg+ac`` / ``ag`` (``None``: the method's default).
        kind: ``auto``, ``activation``, ``velocity`` or ``epsilon`` (``sg`` / ``sg+ac``; ``None``: ``auto``).
        layers: transformer blocks steered by ``kind: activation``, e.g. ``[-2, -1]``.
        executor: the executor of ``sg`` / ``ag`` (``cl``, ``ol``, ``ema``, ``ac``).
        params: the method's other parameters, as the harness config's ``methods.<method>`` (e.g. ``tau``,
            ``blend``, ``period`` for AC; ``h`` for OL).
        device: torch device (``None``: CUDA when available).
        ddim_steps: denoising steps of a LeRobot checkpoint (``None``: its own).
        full_chunk: a diffusion checkpoint returns its whole predicted future (as ``sgac-eval``'s default).
        max_batch_size: vla-eval's; must stay 1 (each session's row is its own loop).
    """

    def __init__(
        self,
        policy: str = "default",
        method: str = "sg+ac",
        w: float | None = None,
        kind: str | None = None,
        layers: list[int] | None = None,
        executor: str | None = None,
        params: dict[str, Any] | None = None,
        device: str | None = None,
        ddim_steps: int | None = None,
        full_chunk: bool = True,
        max_batch_size: int = 1,
    ) -> None:
        if max_batch_size != 1:
            raise ValueError(f"args.max_batch_size: each session runs its own episode loop; it must be 1, got "
                             f"{max_batch_size!r}")
        super().__init__(chunk_size=None, max_batch_size=1)
        if not isinstance(policy, str) or not policy:
            raise ValueError(f"args.policy must be a built-in policy name or a checkpoint directory, got {policy!r}")
        try:
            source = resolve_policy(policy, device=device, num_inference_steps=ddim_steps, full_chunk=full_chunk,
                                    quiet=True)
        except ValueError as exc:
            raise ValueError(f"args.policy: {exc}") from None
        if isinstance(source, ScriptedSource) or policy == "scripted":
            raise ValueError(f"args.policy {policy!r}: the scripted expert reads the simulator itself, which lives "
                             "with the benchmark; serve a LeRobot checkpoint")
        self.source = source
        flat = {"w": w, "kind": kind, "layers": layers, "executor": executor}
        self.spec = _method(method, flat, params, source)
        self.benchmark = benchmark_of_convention(source.convention)
        self.settings = EnvSettings(benchmark=self.benchmark.name, convention=source.convention)
        self.shared = source.load_shared()  # the weights load here, before the server accepts connections
        self._rows: dict[str, ExternalRow] = {}
        self._fallback_seed: dict[str, int] = {}
        self._guard = threading.Lock()
        logger.info("SGACModelServer: policy %s, method %s", source.describe(), self.spec.label)

    # ------------------------------------------------------------------ handshake
    def get_observation_params(self) -> dict[str, Any]:
        """What the benchmark should send (auto-merged into its ``params``): the policy's observation
        ``convention``, ``obs_mode`` and, from a checkpoint's ``sgac_env.json``, ``image_size`` / ``render``."""
        out: dict[str, Any] = {"convention": self.source.convention, "obs_mode": self.source.obs_mode}
        out.update({k: v for k, v in self.source.env_defaults().items() if k in ("image_size", "render")})
        return out

    def get_action_spec(self) -> dict[str, DimSpec]:
        return action_spec(self.benchmark)

    def get_observation_spec(self) -> dict[str, DimSpec]:
        return {}

    # ------------------------------------------------------------------ episodes
    async def on_episode_start(self, config: dict[str, Any], ctx: SessionContext) -> None:
        await super().on_episode_start(config, ctx)
        sid = ctx.session_id
        with self._guard:
            old = self._rows.pop(sid, None)
            if old is not None:
                old.close()
            if self.spec.guided and any(row.running for row in self._rows.values()):
                raise RuntimeError(f"method {self.spec.name!r} guides the one model with one episode's past: it "
                                   "serves one episode at a time (run vla-eval without sharding)")
            self._rows[sid] = ExternalRow(self.source, self.settings, self.shared)
        task = config.get("task") or {}
        episode = task.get("episode_idx", 0)
        self._fallback_seed[sid] = int(episode) if isinstance(episode, int) and episode >= 0 else 0

    async def on_episode_end(self, result: dict[str, Any], ctx: SessionContext) -> None:
        await super().on_episode_end(result, ctx)
        with self._guard:
            row = self._rows.pop(ctx.session_id, None)
            if row is not None:
                row.close()
            self._fallback_seed.pop(ctx.session_id, None)

    def _policy_obs(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """The observation as the policy reads it: under a ``lerobot`` convention the arrays become torch
        tensors again (they travel as NumPy)."""
        out = dict(obs)
        if self.source.convention in LEROBOT_CONVENTIONS:
            import torch

            for key, value in out.items():
                if key.startswith("observation.") and isinstance(value, np.ndarray):
                    out[key] = torch.from_numpy(np.ascontiguousarray(value))
        return out

    def predict(self, obs: dict[str, Any], ctx: SessionContext) -> dict[str, Any]:
        """One action for this control step's observation (the module docstring)."""
        sid = ctx.session_id
        row = self._rows.get(sid)
        if row is None:
            raise RuntimeError("an observation before EPISODE_START: the session has no episode")
        policy_obs = self._policy_obs(obs)
        if not row.running:
            seed = obs.get("episode_seed", self._fallback_seed.get(sid, 0))
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise ValueError(f"observation episode_seed must be an int >= 0, got {seed!r}")
            task = obs.get("task_index", 0)
            episode = Episode(method=self.spec, P=0.0, task=int(task) if isinstance(task, int) else 0, init=0,
                              seed=int(seed))
            row.start(episode, policy_obs)
            action = row.act()
        else:
            action = row.act(policy_obs)
        driver = row.driver
        assert driver is not None
        last = driver.trace[-1]
        counts = row.summary()
        return {"actions": np.asarray(action, dtype=np.float32), "queried": bool(last.queried[0]),
                "replanned": bool(last.replanned[0]), "model_calls": counts["model_calls"],
                "replans": counts["replans"]}


def _server_argv(argv: list[str], scratch: Path) -> list[str]:
    """``argv`` for vla-eval's ``run_server`` with each ``--config`` YAML (vla-eval's server-config layout:
    ``extends``, ``script``, ``args`` with ``port`` / ``host`` inside) rewritten as ``run_server`` reads it: ``port``
    and ``host`` lifted out of ``args`` to ``--port`` / ``--host`` (as ``vla-eval serve`` does), placed before the
    remaining arguments so the command line still overrides them."""
    import yaml
    from vla_eval.cli.config_loader import load_config

    out: list[str] = []
    lifted: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        path = argv[i + 1] if arg == "--config" and i + 1 < len(argv) else None
        if arg.startswith("--config="):
            path = arg.partition("=")[2]
        if path is None:
            out.append(arg)
            i += 1
            continue
        config = load_config(path)
        args = dict(config.get("args") or {})
        for key in ("host", "port"):
            if key in args:
                lifted += [f"--{key}", str(args.pop(key))]
        config["args"] = args
        target = scratch / f"server-{len(lifted)}-{Path(path).name}"
        target.write_text(yaml.safe_dump(config), encoding="utf-8")
        out += ["--config", str(target)]
        i += 1 if arg.startswith("--config=") else 2
    if not any(a in ("--host", "--address") or a.startswith(("--host=", "--address=")) for a in lifted + out):
        lifted = ["--host", DEFAULT_HOST, *lifted]  # loopback unless asked: vla-eval's own default is 0.0.0.0
    return lifted + out


def main(argv: list[str] | None = None) -> None:
    """``python -m eval_libero.vla_eval.server [--config YAML] [--port N] [--args.<key> VALUE ...]``: vla-eval's
    server entry point (``run_server``) for :class:`SGACModelServer`; a ``--config`` is a vla-eval server YAML
    (``configs/vla_eval/server_*.yaml``)."""
    import sys
    import tempfile

    from vla_eval.model_servers.serve import run_server

    with tempfile.TemporaryDirectory(prefix="sgac-vla-eval-") as scratch:
        args = _server_argv(list(sys.argv[1:] if argv is None else argv), Path(scratch))
        sys.argv = [sys.argv[0], *args]
        run_server(SGACModelServer)


if __name__ == "__main__":
    main()
