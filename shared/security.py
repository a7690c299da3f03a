"""CURVE for the sockets that cross hosts (docs/DESIGN.md Sec. 2), the one place that decides it.

Rule, the same in every process so both ends of a connection agree:

- a process given `--keys DIR` speaks CURVE on every socket, bound or connected;
- a process without keys speaks plain ZMTP (NULL), and may bind only loopback endpoints
  (127.x, localhost, ::1, ipc://, inproc://); binding anything else (an interface address,
  0.0.0.0, *) is refused before anything starts, naming the address and the missing key files,
  unless `--insecure` says so explicitly (then a loud warning).

A server checks clients against an allowlist directory of public keys with pyzmq's
`ThreadAuthenticator` (ZAP), one per zmq context, started before the first CURVE bind; a client
whose key is not listed never gets a message through (the server's sockets never see it) and
its handshake fails with ZAP status 400, which `HandshakeWatch` turns into a clear error.

The key layout (`lucidzero keys`, shared/keys.py): a per-host directory given as `--keys DIR`:

    DIR/server.key, DIR/server.key_secret  server pair      (learner+replay host only)
    DIR/allowed/*.key                      allowlist        (learner+replay host only)
    DIR/server.key                         server's public  (every host)
    DIR/client.key, DIR/client.key_secret  this host's pair (every host that connects)

Key files are zmq certificates (Z85, as `zmq.auth.create_certificates` writes them); no pickle.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import stat
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils import z85
from zmq.utils.monitor import recv_monitor_message

from shared.config import ConfigError

_log = logging.getLogger("shared.security")

SERVER_PUBLIC = "server.key"
SERVER_SECRET = "server.key_secret"
CLIENT_PUBLIC = "client.key"
CLIENT_SECRET = "client.key_secret"
ALLOWLIST = "allowed"


class SecurityError(ConfigError):
    """A socket cannot be secured as the rule requires (missing keys, no --insecure).
    A ConfigError, so the CLI reports it and exits 2 before anything starts."""


def endpoint_host(endpoint: str) -> str:
    """The host part of a zmq endpoint ('' for ipc:// and inproc://)."""
    scheme, _, rest = endpoint.partition("://")
    if scheme in ("ipc", "inproc"):
        return ""
    rest = rest.split(";", 1)[-1]  # tcp://src;dest: the destination
    host = rest.rsplit(":", 1)[0] if ":" in rest else rest
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def is_loopback(endpoint: str) -> bool:
    """True for endpoints no other host can reach: ipc://, inproc://, tcp on 127.0.0.0/8,
    ::1, localhost, the `lo` interface. A wildcard (*, 0.0.0.0, ::) is not loopback."""
    scheme = endpoint.partition("://")[0]
    if scheme in ("ipc", "inproc"):
        return True
    host = endpoint_host(endpoint)
    if host in ("localhost", "lo"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # an interface name, a host name or a wildcard


def _secret_key_warning(path: Path) -> None:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        _log.warning("%s can be read by other users (mode %o); chmod 600 it",
                     path, stat.S_IMODE(mode))


def _load_key_file(path: Path, secret: bool) -> tuple[bytes, bytes | None]:
    try:
        public, secret_key = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as e:
        raise SecurityError(f"cannot read the key file {path}: {e}") from None
    if secret and not secret_key:
        raise SecurityError(f"{path} holds no secret key (expected a .key_secret file)")
    if secret:
        _secret_key_warning(path)
    return public, secret_key


@dataclass(frozen=True)
class SecurityConfig:
    """What a process was told about security: `--keys DIR` and `--insecure`."""

    keys_dir: Path | None = None
    insecure: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SecurityConfig:
        keys = getattr(args, "keys", None)
        return cls(Path(keys) if keys else None, bool(getattr(args, "insecure", False)))

    @property
    def curve(self) -> bool:
        """Every socket of this process speaks CURVE."""
        return self.keys_dir is not None

    def _file(self, name: str) -> Path:
        assert self.keys_dir is not None
        return self.keys_dir / name

    @property
    def allowlist_dir(self) -> Path:
        return self._file(ALLOWLIST)

    # -- checks, before anything starts ----------------------------------------------------
    def check_bind(self, endpoint: str) -> str:
        """How `endpoint` will be bound: "curve", "loopback" (plain) or "insecure" (plain,
        warned). SecurityError if it may not be bound at all, naming what is missing."""
        if self.curve:
            missing = [str(p) for p in (self._file(SERVER_PUBLIC), self._file(SERVER_SECRET))
                       if not p.is_file()]
            allowed = sorted(self.allowlist_dir.glob("*.key")) if self.allowlist_dir.is_dir() \
                else []
            if not allowed:
                missing.append(f"{self.allowlist_dir}/*.key (the allowlist of client keys)")
            if missing:
                raise SecurityError(
                    f"cannot bind {endpoint} with CURVE: missing {', '.join(missing)}; give "
                    f"--keys the learner+replay host's directory made by `lucidzero keys` "
                    f"(<out>/server)")
            return "curve"
        if is_loopback(endpoint):
            return "loopback"
        if self.insecure:
            return "insecure"
        raise SecurityError(
            f"refusing to bind {endpoint} without CURVE: it is not a loopback address, so other "
            f"hosts can reach it. Make keys with `lucidzero keys --out KEYS` and give "
            f"--keys KEYS/server (needs server.key, server.key_secret and allowed/*.key), or "
            f"bind 127.0.0.1, or accept anyone on the network with --insecure")

    def check_client(self) -> None:
        """SecurityError if this process has keys but not the files a client needs."""
        if not self.curve:
            return
        missing = [str(p) for p in (self._file(SERVER_PUBLIC), self._file(CLIENT_SECRET))
                   if not p.is_file()]
        if missing:
            raise SecurityError(
                f"--keys {self.keys_dir}: missing {', '.join(missing)}; a host that connects "
                f"needs the server's public key and its own key pair, as `lucidzero keys` "
                f"writes them (<out>/<client name>/, or <out>/server on the learner host)")

    # -- keys -------------------------------------------------------------------------------
    def server_keypair(self) -> tuple[bytes, bytes]:
        public, secret = _load_key_file(self._file(SERVER_SECRET), secret=True)
        assert secret is not None
        return public, secret

    def server_public_key(self) -> bytes:
        return _load_key_file(self._file(SERVER_PUBLIC), secret=False)[0]

    def client_keypair(self) -> tuple[bytes, bytes]:
        public, secret = _load_key_file(self._file(CLIENT_SECRET), secret=True)
        assert secret is not None
        return public, secret

    # -- sockets ----------------------------------------------------------------------------
    def configure_server(self, sock: zmq.Socket, bind_addr: str) -> str:
        """Secure a socket about to bind `bind_addr` (call before bind). Returns the mode."""
        mode = self.check_bind(bind_addr)
        if mode == "curve":
            domain = start_authenticator(sock.context, self.allowlist_dir)
            if domain != "*":
                sock.zap_domain = domain.encode()
            public, secret = self.server_keypair()
            sock.curve_secretkey = secret
            sock.curve_publickey = public
            sock.curve_server = True
        elif mode == "insecure":
            _log.warning("%s is bound WITHOUT encryption or "
                         "authentication (--insecure): anyone who can reach it can push data "
                         "and fetch weights. Use --keys for anything but a private network.",
                         bind_addr)
        return mode

    def configure_client(self, sock: zmq.Socket) -> bool:
        """Secure a socket about to connect (call before connect); True if CURVE."""
        if not self.curve:
            return False
        self.check_client()
        configure_client(sock, self.server_public_key(), self.client_keypair())
        return True

    def describe(self) -> str:
        if self.curve:
            return f"CURVE, keys {self.keys_dir}"
        return "no keys (loopback only" + (", --insecure)" if self.insecure else ")")


NO_SECURITY = SecurityConfig()
"""The default: plain sockets, loopback binds only."""


def configure_client(sock: zmq.Socket, server_public_key: bytes,
                     client_keypair: tuple[bytes, bytes]) -> None:
    """CURVE client options (before connect): our pair, and the server we expect."""
    public, secret = client_keypair
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_serverkey = server_public_key


def add_security_arguments(p: argparse.ArgumentParser) -> None:
    """--keys and --insecure, the same on every role."""
    p.add_argument("--keys", default=None, metavar="DIR",
                   help="CURVE keys of this host, made by `lucidzero keys` (<out>/server on the "
                        "learner+replay host, <out>/<name> on an actor host); every socket "
                        "then speaks CURVE. Without it only loopback addresses may be bound")
    p.add_argument("--insecure", action="store_true",
                   help="allow binding a non-loopback address without keys (no encryption, no "
                        "authentication: anyone who can reach the port may push data and "
                        "fetch weights)")


# ----------------------------------------------------------------------------------------------
# The authenticator: one per context
# ----------------------------------------------------------------------------------------------


class AllowlistAuthenticator(ThreadAuthenticator):
    """pyzmq's ThreadAuthenticator, logging each denied key (at most once a minute per key,
    with a count) and counting denials: pyzmq itself logs them at debug level only."""

    def __init__(self, context: zmq.Context) -> None:
        super().__init__(context)
        self.denied = 0
        self._address = ""
        self._last_logged: dict[bytes, tuple[float, int]] = {}

    async def handle_zap_message(self, msg: list[bytes]) -> None:
        self._address = msg[3].decode("utf-8", "replace") if len(msg) > 3 else "?"
        await super().handle_zap_message(msg)

    async def _authenticate_curve(self, domain: str, client_key: bytes) -> tuple[bool, bytes]:
        allowed, reason = await super()._authenticate_curve(domain, client_key)
        if not allowed:
            self.denied += 1
            key = z85.encode(client_key)
            now = time.monotonic()
            last, count = self._last_logged.get(key, (-1e9, 0))
            if now - last >= 60.0:
                more = f" ({count} more denials since the last report)" if count else ""
                _log.warning("ZAP denied a CURVE client from %s: key %s is not in "
                             "the allowlist (%s)%s", self._address, key.decode(),
                             reason.decode(), more)
                self._last_logged[key] = (now, 0)
            else:
                self._last_logged[key] = (last, count + 1)
        return allowed, reason


@dataclass
class _ContextAuth:
    context: zmq.Context
    auth: AllowlistAuthenticator
    domains: dict[Path, str]


_auth_lock = threading.Lock()
_auths: dict[int, _ContextAuth] = {}


def start_authenticator(context: zmq.Context, allowlist_dir: Path) -> str:
    """Start (once per context) the ZAP authenticator and load `allowlist_dir` into it; return
    the ZAP domain its sockets use: "*" for the first allowlist of a context (the normal case:
    one per process), a domain of its own for any other (tests serving two runs in one process).
    The allowlist is read now: restart the server after changing it."""
    allowlist_dir = Path(allowlist_dir).resolve()
    keys = zmq.auth.load_certificates(allowlist_dir)  # OSError if not a directory
    if not keys:
        raise SecurityError(f"the allowlist {allowlist_dir} holds no *.key files")
    with _auth_lock:
        entry = _auths.get(id(context))
        if entry is None or entry.context is not context:
            auth = AllowlistAuthenticator(context)
            auth.start()
            entry = _auths[id(context)] = _ContextAuth(context, auth, {})
        domain = entry.domains.get(allowlist_dir)
        if domain is None:
            domain = "*" if not entry.domains else f"lucidzero-{len(entry.domains)}"
            entry.auth.configure_curve(domain=domain, location=str(allowlist_dir))
            entry.domains[allowlist_dir] = domain
            _log.info("CURVE allowlist %s: %d client keys", allowlist_dir, len(keys))
        return domain


def auth_denials(context: zmq.Context) -> int:
    """CURVE handshakes the context's authenticator has refused."""
    entry = _auths.get(id(context))
    return entry.auth.denied if entry is not None and entry.context is context else 0


def stop_authenticator(context: zmq.Context) -> None:
    """Stop the context's authenticator (tests; a process may just exit)."""
    with _auth_lock:
        entry = _auths.pop(id(context), None)
    if entry is not None:
        entry.auth.stop()


# ----------------------------------------------------------------------------------------------
# Client side: why a handshake failed
# ----------------------------------------------------------------------------------------------

_HANDSHAKE_EVENTS = (zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_HANDSHAKE_FAILED_AUTH
                     | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
                     | zmq.EVENT_DISCONNECTED)
_EARLY_DROPS_MEAN_MISMATCH = 2
"""A client without keys whose connection the server closed this many times before any
handshake completed: the server wants CURVE. Which end notices a mechanism mismatch first is a
race; when the server closes first, the client sees only the connection drop."""


def _event_text(event: int, value: int) -> str:
    try:
        name = zmq.Event(event).name
    except ValueError:
        name = str(event)
    if event == zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL:
        codes = {getattr(zmq, n): n for n in dir(zmq) if n.startswith("PROTOCOL_ERROR_")}
        return f"{name} {codes.get(value, value)}"
    return f"{name} ({os.strerror(value) if value else 'no detail'})"


class HandshakeWatch:
    """Watches a connecting socket's ZMTP handshakes (a monitor socket; own endpoint, so it
    does not take `get_monitor_socket`'s). `poll()` returns a message when the server refused
    us outright (ZAP denied our key, or the two ends disagree on CURVE), else None;
    `succeeded` tells whether any handshake completed."""

    _n = 0

    def __init__(self, sock: zmq.Socket, what: str, security: SecurityConfig) -> None:
        HandshakeWatch._n += 1
        self.sock, self.what, self.security = sock, what, security
        addr = f"inproc://lucidzero-handshake-{os.getpid()}-{id(sock)}-{HandshakeWatch._n}"
        sock.monitor(addr, _HANDSHAKE_EVENTS)
        self._mon = sock.context.socket(zmq.PAIR)
        self._mon.linger = 0
        self._mon.connect(addr)
        self.succeeded = False
        self.failure: str | None = None  # the last failure, fatal or not
        self._early_drops = 0  # connections closed before any handshake completed

    def poll(self) -> str | None:
        fatal = None
        while self._mon.poll(0):
            ev = recv_monitor_message(self._mon)
            event, value = ev["event"], ev.get("value", 0)
            if event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                self.succeeded = True
            elif event == zmq.EVENT_DISCONNECTED:
                if self.succeeded:
                    continue
                self._early_drops += 1
                if not self.security.curve and self._early_drops >= _EARLY_DROPS_MEAN_MISMATCH:
                    fatal = self.failure = self._mismatch_text()
            elif event == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                fatal = self.failure = self._denied_text(value)
            elif event == zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL and value in (
                    zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH,):
                fatal = self.failure = self._mismatch_text()
            elif event == zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL and self.security.curve:
                # The server hung up mid-handshake: it could not read our HELLO, which is
                # encrypted to the server key we were given.
                self.failure = (f"{self.what} dropped the CURVE handshake ("
                                f"{os.strerror(value) if value else 'no detail'}): check that "
                                f"{self.security.keys_dir}/{SERVER_PUBLIC} is its public key")
            else:
                self.failure = f"handshake with {self.what} failed: {_event_text(event, value)}"
        return fatal

    def _mismatch_text(self) -> str:
        return (f"{self.what} speaks another security mechanism than this process ("
                f"{'CURVE' if self.security.curve else 'no keys'}): give every role of the "
                f"run --keys, or none")

    def _denied_text(self, status: int) -> str:
        mine = ""
        if self.security.curve:
            try:
                mine = f" {self.security.client_keypair()[0].decode()}"
            except SecurityError:
                pass
        return (f"{self.what} refused our CURVE key{mine} (ZAP status {status}): it is not in "
                f"the server's allowlist; copy {self.security.keys_dir}/{CLIENT_PUBLIC} into "
                f"the server's <keys>/{ALLOWLIST}/ as <name>.key and restart the server")

    def timeout_hint(self) -> str:
        """A sentence to add to a timeout message."""
        if self.poll() is not None or self.failure:
            return f" ({self.failure})"
        if self.security.curve and not self.succeeded:
            return (f"; no CURVE handshake completed: check that the server is up and that "
                    f"{self.security.keys_dir}/{SERVER_PUBLIC} is its public key")
        return ""

    def close(self) -> None:
        try:
            self.sock.monitor(None, 0)
        except zmq.ZMQError:
            pass
        self._mon.close(0)

