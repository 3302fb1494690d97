"""Authentication, TLS and message limits for the async policy server and the robot client.

LeRobot 0.6.1's async inference listens on an insecure gRPC port with no authentication. Anyone who reaches the
port can drive the policy (and, through pickled messages, once could run code; :mod:`sgac_vla.deploy.wire` closes
that). This module adds, all optional and off by default except the local bind and the size limit:

* a **shared token** checked on every call (gRPC metadata ``authorization: Bearer <token>``, compared in constant
  time); a call without it, or with another one, ends ``UNAUTHENTICATED`` before the server does anything;
* **TLS**: the server serves ``--security.tls_cert`` / ``--security.tls_key`` (PEM); the client trusts
  ``root_cert`` (the server's certificate or its CA), so the token and the observations travel encrypted and the
  client knows it talks to the right server;
* a **size limit** on every message (default 64 MiB; gRPC's own limit for unary calls, and the reassembled
  observation stream, which LeRobot sends in 2 MiB chunks): larger ones end ``RESOURCE_EXHAUSTED``;
* **network binds need both**: :func:`build_server` refuses a host other than a loopback address (127.0.0.1,
  ::1, localhost) unless a token and TLS are configured, or ``allow_insecure_network`` says the network is trusted;
* optionally, ``allowed_policies``: the checkpoints a client may ask the server to load (``PERMISSION_DENIED``
  otherwise), since a client names what the server downloads and loads.

The token comes from ``token_file`` (a file holding it; keep it ``chmod 600``), else the ``token`` field, else the
environment variable :data:`TOKEN_ENV` (``SGAC_POLICY_TOKEN``). A command-line flag is visible to every user of the
machine in ``ps``: prefer the file or the variable.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sgac_vla.deploy.wire import DEFAULT_MAX_MESSAGE_BYTES, MessageTooLarge, WireError, decode

__all__ = [
    "TOKEN_ENV",
    "TOKEN_METADATA_KEY",
    "ClientSecurity",
    "SafeActionReceiver",
    "SecurityOptions",
    "abort",
    "build_server",
    "client_channel",
    "is_loopback",
    "receive_stream",
]

logger = logging.getLogger(__name__)

TOKEN_ENV = "SGAC_POLICY_TOKEN"
"""Environment variable holding the shared token (server and client), when no token file is given."""
TOKEN_METADATA_KEY = "authorization"
"""gRPC metadata key of the token; its value is ``"Bearer <token>"``."""


def _read_token(token: str | None, token_file: str | None, what: str) -> str | None:
    if token_file:
        try:
            text = Path(token_file).read_text(encoding="utf-8").strip()
        except OSError as exc:
            raise ValueError(f"{what}.token_file {token_file!r}: cannot read the token ({exc.strerror})") from None
        if not text:
            raise ValueError(f"{what}.token_file {token_file!r} is empty")
        return text
    value = token if token is not None else os.environ.get(TOKEN_ENV)
    if value is not None and not value.strip():
        raise ValueError(f"{what}.token is empty")
    return value.strip() if value else None


def _read_file(path: str | None, flag: str) -> bytes | None:
    if path is None:
        return None
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"{flag} {path!r}: cannot read it ({exc.strerror})") from None


def is_loopback(host: str) -> bool:
    """Whether ``host`` only listens on this machine (``localhost``, 127.0.0.0/8, ``::1``)."""
    if host.strip("[]") == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to a network address


@dataclass
class SecurityOptions:
    """The policy server's ``--security.*`` flags.

    Attributes:
        token_file: file holding the shared token every call must carry (``None``: ``token``, else
            :data:`TOKEN_ENV`, else no token check).
        token: the token itself (prefer ``token_file``: a flag is visible in ``ps``).
        tls_cert: PEM certificate chain the server presents (with ``tls_key``): TLS instead of plaintext.
        tls_key: PEM private key of ``tls_cert``.
        max_message_mb: the largest message accepted, MiB (> 0).
        allow_insecure_network: serve a non-loopback host without token and TLS (a trusted, isolated network).
        allowed_policies: checkpoints (``pretrained_name_or_path``) clients may load; ``None``: any.

    Raises:
        ValueError: a bad value, named as its flag.
    """

    token_file: str | None = None
    token: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    max_message_mb: float = DEFAULT_MAX_MESSAGE_BYTES / 2**20
    allow_insecure_network: bool = False
    allowed_policies: list[str] | None = None

    def __post_init__(self) -> None:
        mb = self.max_message_mb
        if isinstance(mb, bool) or not isinstance(mb, (int, float)) or not 0 < mb < 2048:
            raise ValueError(f"--security.max_message_mb must be a number of MiB in (0, 2048), got {mb!r}")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("--security.tls_cert and --security.tls_key go together (PEM certificate and its key)")

    @property
    def max_message_bytes(self) -> int:
        """The size limit in bytes."""
        return int(self.max_message_mb * 2**20)

    def resolved_token(self) -> str | None:
        """The shared token (from the file, the environment or ``token``), or ``None`` for no check."""
        return _read_token(self.token, self.token_file, "--security")

    @property
    def tls(self) -> bool:
        """Whether the server serves TLS."""
        return self.tls_cert is not None


@dataclass
class ClientSecurity:
    """How :class:`~sgac_vla.deploy.async_server.SGACRobotClient` reaches a secured server.

    Attributes:
        token: the shared token (``None``: ``token_file``, else :data:`TOKEN_ENV`, else none sent).
        token_file: file holding the token.
        root_cert: PEM certificate(s) to trust (the server's self-signed certificate or its CA): TLS on.
        tls_server_name: the name the server's certificate is issued to, when it differs from the address's
            host (e.g. ``"sgac-server"`` while connecting to ``192.168.1.10:8080``).
        max_message_mb: the largest action chunk accepted, MiB.
    """

    token: str | None = None
    token_file: str | None = None
    root_cert: str | None = None
    tls_server_name: str | None = None
    max_message_mb: float = DEFAULT_MAX_MESSAGE_BYTES / 2**20

    @property
    def max_message_bytes(self) -> int:
        return int(self.max_message_mb * 2**20)

    def resolved_token(self) -> str | None:
        if self.token is not None:
            return self.token
        return _read_token(None, self.token_file, "client security")


# ---------------------------------------------------------------------------------------------- server side
def abort(context: Any, status: str, message: str) -> None:
    """End the call with gRPC ``status`` (a ``grpc.StatusCode`` name) and ``message``; without a gRPC context (a
    direct call, as tests make) raise :class:`~sgac_vla.deploy.wire.WireError` instead."""
    import grpc

    if context is None:
        error = WireError(message)
        error.status = status
        raise error
    context.abort(getattr(grpc.StatusCode, status), message)
    raise AssertionError("context.abort returned")  # pragma: no cover - grpc raises


def check_token(context: Any, expected: str | None) -> None:
    """End the call ``UNAUTHENTICATED`` unless it carries ``expected`` (no-op when ``expected`` is ``None``)."""
    if expected is None:
        return
    metadata = dict(context.invocation_metadata()) if context is not None else {}
    given = metadata.get(TOKEN_METADATA_KEY, "")
    if not isinstance(given, str):
        given = ""
    scheme, _, value = given.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(value.encode(), expected.encode()):
        what = "no token" if not given else "a wrong token"
        abort(context, "UNAUTHENTICATED", f"the policy server needs its shared token; this call carried {what}")


def receive_stream(chunks: Iterable[Any], max_bytes: int) -> bytes | None:
    """Reassemble one message LeRobot streams in chunks (``TRANSFER_BEGIN`` / ``MIDDLE`` / ``END``), refusing it
    with :class:`~sgac_vla.deploy.wire.MessageTooLarge` as soon as it grows past ``max_bytes``.

    Returns the bytes at ``TRANSFER_END`` (``None`` when the stream ends before it). Unknown transfer states
    raise :class:`~sgac_vla.deploy.wire.WireError`.
    """
    from lerobot.transport.utils import TransferState

    parts: list[bytes] = []
    size = 0
    for item in chunks:
        state = item.transfer_state
        if state == TransferState.TRANSFER_BEGIN:
            parts, size = [], 0
        elif state not in (TransferState.TRANSFER_MIDDLE, TransferState.TRANSFER_END):
            raise WireError(f"unknown transfer state {state!r}")
        size += len(item.data)
        if size > max_bytes:
            raise MessageTooLarge(f"streamed message exceeds the limit of {max_bytes} bytes")
        parts.append(bytes(item.data))
        if state == TransferState.TRANSFER_END:
            return b"".join(parts)
    return None


def build_server(
    servicer: Any, host: str, port: int, security: SecurityOptions, max_workers: int = 4
) -> tuple[Any, int]:
    """A started-ready (not started) gRPC server for ``servicer`` on ``host:port``: TLS when configured, the size
    limit on every message; returns ``(server, bound_port)`` (``port=0`` picks a free one).

    Raises:
        ValueError: a non-loopback ``host`` without token and TLS (and no ``allow_insecure_network``), an
            unreadable certificate / key / token file, or a port that cannot be bound.
    """
    from concurrent import futures

    import grpc
    from lerobot.transport import services_pb2_grpc  # type: ignore

    token = security.resolved_token()
    if not is_loopback(host) and not (token and security.tls) and not security.allow_insecure_network:
        missing = " and ".join(
            m for m, ok in (("a token (--security.token_file)", token), ("TLS (--security.tls_cert/tls_key)",
                                                                         security.tls)) if not ok
        )
        raise ValueError(
            f"--host={host} serves the network: that needs {missing}, so that only your robot client can reach "
            "the policy (or --security.allow_insecure_network=true on an isolated network you trust)"
        )
    if not is_loopback(host) and not (token and security.tls):
        logger.warning("policy server on %s without %s: anyone on the network can reach it", host,
                       "TLS" if token else "a token")
    limit = security.max_message_bytes + 64 * 1024  # the limit on the payload, plus the message's framing
    options = [("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", limit)]
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers), options=options)
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    address = f"{host}:{port}"
    try:
        if security.tls:
            key = _read_file(security.tls_key, "--security.tls_key")
            cert = _read_file(security.tls_cert, "--security.tls_cert")
            bound = server.add_secure_port(address, grpc.ssl_server_credentials([(key, cert)]))
        else:
            bound = server.add_insecure_port(address)
    except RuntimeError as exc:
        raise ValueError(f"cannot serve on {address}: {exc}") from None
    if not bound:
        raise ValueError(f"cannot serve on {address}")
    return server, bound


# ---------------------------------------------------------------------------------------------- client side
def _token_interceptor(token: str) -> Any:
    """A client interceptor adding ``authorization: Bearer <token>`` to every unary and client-streaming call."""
    import collections

    import grpc

    extra = ((TOKEN_METADATA_KEY, f"Bearer {token}"),)
    fields = ("method", "timeout", "metadata", "credentials", "wait_for_ready", "compression")

    class Details(collections.namedtuple("Details", fields), grpc.ClientCallDetails):  # type: ignore[misc]
        pass

    def with_token(details: Any) -> Any:
        return Details(
            details.method, details.timeout, tuple(details.metadata or ()) + extra, details.credentials,
            getattr(details, "wait_for_ready", None), getattr(details, "compression", None),
        )

    class TokenInterceptor(grpc.UnaryUnaryClientInterceptor, grpc.StreamUnaryClientInterceptor):
        def intercept_unary_unary(self, continuation: Callable, details: Any, request: Any) -> Any:
            return continuation(with_token(details), request)

        def intercept_stream_unary(self, continuation: Callable, details: Any, requests: Any) -> Any:
            return continuation(with_token(details), requests)

    return TokenInterceptor()


def client_channel(address: str, security: ClientSecurity, options: Sequence[tuple[str, Any]] = ()) -> Any:
    """A gRPC channel to ``address``: TLS when ``security.root_cert`` is set, the token on every call when one
    is configured, the size limit on what it receives; ``options`` are further channel options (LeRobot's)."""
    import grpc

    limit = security.max_message_bytes + 64 * 1024
    opts = [(k, v) for k, v in options if k != "grpc.max_receive_message_length"]
    opts.append(("grpc.max_receive_message_length", limit))
    if security.tls_server_name:
        opts.append(("grpc.ssl_target_name_override", security.tls_server_name))
    root = _read_file(security.root_cert, "root_cert")
    if root is not None:
        channel = grpc.secure_channel(address, grpc.ssl_channel_credentials(root_certificates=root), opts)
    else:
        channel = grpc.insecure_channel(address, opts)
    token = security.resolved_token()
    return grpc.intercept_channel(channel, _token_interceptor(token)) if token else channel


class SafeActionReceiver:
    """Mixin for LeRobot's ``RobotClient``: the action chunks the server sends are decoded with the allow-list
    codec (:func:`sgac_vla.deploy.wire.decode`), never with ``pickle.loads``; a refused chunk is logged, counted
    in :attr:`refused_chunks` and dropped, and the client keeps running.

    The host class sets ``_max_message_bytes`` and may call :meth:`_use_channel` to replace LeRobot's insecure
    channel.
    """

    refused_chunks: int = 0
    _max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES

    def _use_channel(self, channel: Any) -> None:
        from lerobot.transport import services_pb2_grpc  # type: ignore

        old = getattr(self, "channel", None)
        self.channel = channel
        self.stub = services_pb2_grpc.AsyncInferenceStub(channel)
        if old is not None:
            old.close()

    def receive_actions(self, verbose: bool = False) -> None:
        """LeRobot's receiving loop (``GetActions`` until the client stops), decoding safely."""
        import grpc
        from lerobot.transport import services_pb2  # type: ignore

        client: Any = self
        client.start_barrier.wait()
        client.logger.info("Action receiving thread starting")
        while client.running:
            try:
                reply = client.stub.GetActions(services_pb2.Empty())
                if len(reply.data) == 0:
                    continue  # no chunk this time
                try:
                    actions = decode(reply.data, "actions", self._max_message_bytes)
                except WireError as err:
                    self.refused_chunks += 1
                    client.logger.error(f"refused an action chunk from the policy server: {err}")
                    continue
                device = client.config.client_device
                if device != "cpu":
                    for action in actions:
                        action.action = action.get_action().to(device)
                client.action_chunk_size = max(client.action_chunk_size, len(actions))
                client._aggregate_action_queues(actions, client.config.aggregate_fn)
                client.must_go.set()  # after a chunk, the next empty queue sends its observation at once
            except grpc.RpcError as e:
                client.logger.error(f"Error receiving actions: {e}")
