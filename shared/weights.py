"""Weight broadcast: the learner serves its weights by version; actors follow the newest.

Three parts (docs/DESIGN.md Sec. 2):

- `WeightsManifest`: the fixed layout of a model's weights as one float32 vector, derived from the
  state_dict's keys and shapes (same config -> same manifest). It is what the shared-memory slot
  holds; never pickle.
- `ShmWeightsWriter` / `ShmWeightsReader`: a shared-memory slot for actors on the learner's host
  (multiprocessing.shared_memory), a double buffer with a version counter per buffer and a
  seqlock-style check, as Sample Factory does: the writer fills the buffer readers are not
  pointed at, bumping that buffer's sequence number to odd before and to even after; a reader
  copies the active buffer and keeps the copy only if the sequence number was even and unchanged
  across the copy. A reader never returns a half-written version.
- `WeightsServer` / `WeightsClient`: the TCP path for remote actors. The learner announces only
  the version number on PUB (a lost announce costs nothing: clients also poll), and serves
  WEIGHTS_REQUEST(have_version) on ROUTER with WEIGHTS when it has newer ones, else with a
  WEIGHTS_ANNOUNCE naming its current version (the small "none newer" reply). The server runs in
  its own thread, so a long train step never delays a fetch. Both sockets are secured by
  `shared.security` (CURVE with an allowlist when the learner has --keys; a non-loopback bind
  without keys is refused unless --insecure), and so are the client's DEALER and SUB.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import zmq

from shared import sockets, wire
from shared.logs import say
from shared.security import NO_SECURITY, HandshakeWatch, SecurityConfig
from shared.wire import Kind, WireError

_log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# Manifest
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ManifestEntry:
    name: str  # state_dict key
    shape: tuple[int, ...]
    dtype: str  # the tensor's own dtype (restored on load); stored as float32 in the slot
    offset: int  # first float32 element in the flat vector
    size: int  # elements


@dataclass(frozen=True)
class WeightsManifest:
    """Layout of a state_dict as one flat float32 vector: entries in state_dict order."""

    entries: tuple[ManifestEntry, ...]

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> WeightsManifest:
        entries, offset = [], 0
        for name, tensor in state.items():
            arr = _as_numpy(tensor)
            if arr.dtype.kind not in "fiub":
                raise ValueError(f"weight {name!r} has dtype {arr.dtype}; not a number tensor")
            if arr.dtype.kind == "i" and arr.size and np.abs(arr).max() >= 2**24:
                raise ValueError(f"weight {name!r}: integers this large do not fit float32")
            entries.append(ManifestEntry(name, tuple(arr.shape), arr.dtype.str, offset, arr.size))
            offset += arr.size
        if not entries:
            raise ValueError("a manifest needs at least one tensor")
        return cls(tuple(entries))

    @property
    def num_floats(self) -> int:
        last = self.entries[-1]
        return last.offset + last.size

    @property
    def nbytes(self) -> int:
        return 4 * self.num_floats

    def digest(self) -> int:
        """A 63-bit hash of names, shapes and dtypes: a reader refuses a slot laid out otherwise."""
        canon = json.dumps([[e.name, list(e.shape), e.dtype] for e in self.entries])
        return int.from_bytes(hashlib.sha256(canon.encode()).digest()[:8], "little") >> 1

    def flatten_into(self, state: Mapping[str, Any], out: np.ndarray) -> None:
        """Write `state` (torch tensors or numpy arrays, this manifest's keys) into `out`."""
        if set(state) != {e.name for e in self.entries}:
            missing = sorted({e.name for e in self.entries} - set(state))
            extra = sorted(set(state) - {e.name for e in self.entries})
            raise ValueError(f"state does not match the manifest: missing {missing[:5]}, "
                             f"unknown {extra[:5]}")
        for e in self.entries:
            arr = _as_numpy(state[e.name])
            if tuple(arr.shape) != e.shape:
                raise ValueError(f"weight {e.name!r} has shape {list(arr.shape)}, manifest "
                                 f"{list(e.shape)}")
            out[e.offset:e.offset + e.size] = arr.reshape(-1)

    def unflatten(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """Named arrays (copies, in their own dtypes) from a flat float32 vector."""
        return {e.name: flat[e.offset:e.offset + e.size].astype(np.dtype(e.dtype)).reshape(e.shape)
                for e in self.entries}


def _as_numpy(tensor: Any) -> np.ndarray:
    if hasattr(tensor, "detach"):
        tensor = tensor.detach().cpu().numpy()
    return np.asarray(tensor)


@dataclass(frozen=True)
class WeightsSnapshot:
    """One published version: `tensors` are named numpy arrays (the model's state_dict)."""

    version: int
    learner_step: int
    tensors: dict[str, np.ndarray]
    source: str = ""  # "shm", "tcp" or "" (local)
    env_steps: float = float("nan")  # env steps of the run when published (NaN: not sent)


def state_dict_to_numpy(state: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """A torch state_dict as contiguous numpy copies (float32 stays float32)."""
    return {k: np.ascontiguousarray(_as_numpy(v)).copy() for k, v in state.items()}


def load_snapshot(model: Any, snap: WeightsSnapshot) -> None:
    """Load a snapshot into a torch model (strict: every key, every shape)."""
    # torch only here: the weights wire itself is torch-free (state dicts are read by duck
    # typing), and processes without torch import it (bench pipeline's spawned weights follower)
    import torch

    model.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in snap.tensors.items()})


# ----------------------------------------------------------------------------------------------
# Shared-memory slot
# ----------------------------------------------------------------------------------------------

_MAGIC = 0x4C5A57534C4F5431  # "LZWSLOT1"
_HEADER_INTS = 16
# header layout (int64): magic, manifest digest, floats per buffer, active buffer (-1 none),
# seq[0], seq[1], version[0], version[1], learner_step[0], learner_step[1], writes,
# env_steps[0], env_steps[1]
_H_MAGIC, _H_DIGEST, _H_FLOATS, _H_ACTIVE = 0, 1, 2, 3
_H_SEQ, _H_VERSION, _H_STEP, _H_WRITES, _H_ENV = 4, 6, 8, 10, 11
_HEADER_BYTES = 8 * _HEADER_INTS


def _shm_size(manifest: WeightsManifest) -> int:
    return _HEADER_BYTES + 2 * manifest.nbytes


class ShmWeightsWriter:
    """The learner's side of the slot: creates the shared memory, publishes versions into it.

    Buffers start filled with NaN (Sample Factory's sentinel), so data that was never written
    shows. `close()` unlinks the segment.
    """

    def __init__(self, name: str, manifest: WeightsManifest) -> None:
        self.manifest = manifest
        self.name = name
        try:
            self.shm = shared_memory.SharedMemory(name=name, create=True, size=_shm_size(manifest))
        except FileExistsError:
            # A learner killed without cleanup left it; ours replaces it. Its magic is cleared
            # first, so readers still mapping it see it is dead and re-attach by name.
            stale = _attach_untracked(name)
            if stale.size >= _HEADER_BYTES:
                np.ndarray((_HEADER_INTS,), dtype=np.int64, buffer=stale.buf)[_H_MAGIC] = 0
            stale.close()
            stale.unlink()
            self.shm = shared_memory.SharedMemory(name=name, create=True, size=_shm_size(manifest))
        self._hdr = np.ndarray((_HEADER_INTS,), dtype=np.int64, buffer=self.shm.buf)
        n = manifest.num_floats
        self._bufs = [np.ndarray((n,), dtype=np.float32, buffer=self.shm.buf,
                                 offset=_HEADER_BYTES + i * manifest.nbytes) for i in range(2)]
        for b in self._bufs:
            b.fill(np.nan)
        self._hdr[:] = 0
        self._hdr[_H_ACTIVE] = -1
        self._hdr[_H_VERSION:_H_VERSION + 2] = -1
        self._hdr[_H_DIGEST] = manifest.digest()
        self._hdr[_H_FLOATS] = n
        self._hdr[_H_MAGIC] = _MAGIC  # last: a reader that sees the magic sees a valid header

    def publish(self, version: int, state: Mapping[str, Any], learner_step: int = 0,
                env_steps: float = 0.0) -> None:
        """Write `state` as `version` into the inactive buffer, then point readers at it."""
        active = int(self._hdr[_H_ACTIVE])
        b = 0 if active < 0 else 1 - active
        self.begin_write(b)
        self.manifest.flatten_into(state, self._bufs[b])
        self._hdr[_H_VERSION + b] = version
        self._hdr[_H_STEP + b] = learner_step
        self._hdr[_H_ENV + b] = int(env_steps)
        self.end_write(b)

    def begin_write(self, b: int) -> None:
        """Mark buffer b as being written (its sequence number goes odd)."""
        self._hdr[_H_SEQ + b] += 1

    def end_write(self, b: int) -> None:
        """Mark buffer b complete (sequence number even again) and make it the active one."""
        self._hdr[_H_SEQ + b] += 1
        self._hdr[_H_ACTIVE] = b
        self._hdr[_H_WRITES] += 1

    @property
    def version(self) -> int:
        a = int(self._hdr[_H_ACTIVE])
        return -1 if a < 0 else int(self._hdr[_H_VERSION + a])

    def close(self) -> None:
        if self._hdr is not None:
            self._hdr[_H_MAGIC] = 0  # readers of this mapping: the slot is gone, re-attach
        self._hdr = None  # drop the views before closing the mapping
        self._bufs = []
        try:
            self.shm.close()
            self.shm.unlink()
        except (FileNotFoundError, BufferError):
            pass


def _attach_untracked(name: str) -> shared_memory.SharedMemory:
    """Attach to an existing segment without registering it with the resource tracker.

    Python < 3.13 registers attached segments too, so the tracker would unlink the learner's
    segment when a reader exits (and a spawned child shares its parent's tracker, so
    unregistering afterwards would drop the creator's registration). The learner owns it.
    """
    register = resource_tracker.register

    def register_all_but_shm(rname: str, rtype: str) -> None:
        if rtype != "shared_memory":
            register(rname, rtype)

    resource_tracker.register = register_all_but_shm
    try:
        return shared_memory.SharedMemory(name=name)
    finally:
        resource_tracker.register = register


class SlotNotReady(ValueError):
    """The named shared memory holds no valid weights slot header (yet, or any more)."""


class ShmWeightsReader:
    """An actor's side of the slot. `read(newer_than)` returns a consistent snapshot or None."""

    def __init__(self, name: str, manifest: WeightsManifest) -> None:
        self.manifest = manifest
        self.name = name
        self.shm = _attach_untracked(name)  # FileNotFoundError if not there yet
        self._ino = os.fstat(self.shm._fd).st_ino  # which segment the name named (`stale`)
        if self.shm.size < _shm_size(manifest):
            raise ValueError(f"shared memory {name!r} is {self.shm.size} bytes; this model's "
                             f"slot needs {_shm_size(manifest)}")
        self._hdr = np.ndarray((_HEADER_INTS,), dtype=np.int64, buffer=self.shm.buf)
        if int(self._hdr[_H_MAGIC]) != _MAGIC:
            raise SlotNotReady(f"shared memory {name!r} is not a LucidZero weights slot (or its "
                               f"writer has not finished creating it, or has closed it)")
        if int(self._hdr[_H_DIGEST]) != manifest.digest():
            raise ValueError(f"shared memory {name!r} holds another model's weights (manifest "
                             f"digest {int(self._hdr[_H_DIGEST]):x}, this model "
                             f"{manifest.digest():x}); start both from the same config")
        n = manifest.num_floats
        self._bufs = [np.ndarray((n,), dtype=np.float32, buffer=self.shm.buf,
                                 offset=_HEADER_BYTES + i * manifest.nbytes) for i in range(2)]
        self.retries = 0  # reads that found a buffer being written, or rewritten mid-copy

    @property
    def stale(self) -> bool:
        """The writer closed this slot, or the name now names another segment (a restarted
        learner's; the killed one's was unlinked by its resource tracker or by the new
        writer): attach again by name to see newer versions."""
        if int(self._hdr[_H_MAGIC]) != _MAGIC:
            return True
        try:
            return os.stat(f"/dev/shm/{self.name.lstrip('/')}").st_ino != self._ino
        except FileNotFoundError:
            return True

    def latest_version(self) -> int:
        a = int(self._hdr[_H_ACTIVE])
        return -1 if a < 0 else int(self._hdr[_H_VERSION + a])

    def _copy_out(self, b: int) -> np.ndarray:
        return self._bufs[b].copy()

    def read(self, newer_than: int = -1, max_tries: int = 100) -> WeightsSnapshot | None:
        """The active version if it is newer than `newer_than`, copied out consistently; None if
        there is none newer (or the writer kept rewriting for `max_tries` attempts)."""
        for _ in range(max_tries):
            b = int(self._hdr[_H_ACTIVE])
            if b < 0:
                return None
            s1 = int(self._hdr[_H_SEQ + b])
            if s1 & 1:  # being written: the writer flips `active` only after it finished
                self.retries += 1
                time.sleep(0.0005)
                continue
            version = int(self._hdr[_H_VERSION + b])
            if version <= newer_than:
                return None
            step = int(self._hdr[_H_STEP + b])
            env = float(self._hdr[_H_ENV + b])
            flat = self._copy_out(b)
            if int(self._hdr[_H_SEQ + b]) != s1 or int(self._hdr[_H_VERSION + b]) != version:
                self.retries += 1  # rewritten while we copied: that copy may be torn
                continue
            return WeightsSnapshot(version, step, self.manifest.unflatten(flat), source="shm",
                                   env_steps=env)
        return None

    def close(self) -> None:
        self._hdr = None
        self._bufs = []
        try:
            self.shm.close()
        except BufferError:
            pass


# ----------------------------------------------------------------------------------------------
# TCP: announce on PUB, fetch over DEALER -> ROUTER
# ----------------------------------------------------------------------------------------------

_MAX_WEIGHTS_MSG = 256 * 1024 * 1024


def configure_socket(sock: zmq.Socket, *, max_msg: int = _MAX_WEIGHTS_MSG,
                     hwm: int | None = None) -> None:
    """The weights link's row of shared.sockets.OPTIONS (docs/DESIGN.md Sec. 2)."""
    sockets.configure(sock, "weights", max_msg=max_msg, hwm=hwm)


def announce_address(addr: str) -> str:
    """Default PUB address of a learner serving fetches on `addr`: the next port."""
    parts = urlsplit(addr)
    if parts.scheme != "tcp" or parts.port is None:
        raise ValueError(f"learner address must look like tcp://HOST:PORT, got {addr!r}")
    return f"tcp://{parts.hostname}:{parts.port + 1}"


class WeightsServer:
    """ROUTER (fetch) and PUB (announce) sockets in a background thread.

    `publish(version, state, learner_step)` may be called from any thread; it encodes the message
    once per version. Clients send HELLO first (config hash checked; the reply names the PUB
    port), then WEIGHTS_REQUEST(have_version).
    """

    def __init__(self, bind: str, config_hash: str, announce_bind: str | None = None,
                 reannounce_s: float = 2.0, security: SecurityConfig | None = None) -> None:
        self.config_hash = config_hash
        self.bind = bind
        self.announce_bind = announce_bind or announce_address(bind)
        self.security = security or NO_SECURITY
        for addr in (self.bind, self.announce_bind):
            self.security.check_bind(addr)  # SecurityError here, not in the thread
        self.reannounce_s = reannounce_s
        self.rejects = wire.RejectCounter("weights server", logger=_log)
        self.requests = 0
        self.sent = 0
        self.handler_errors = 0  # requests whose handling raised (the server went on)
        self._lock = threading.Lock()
        self._frames: list[Any] | None = None
        self._version = 0
        self._dirty = False
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._ctx = zmq.Context.instance()
        self._thread = threading.Thread(target=self._serve, name="weights-server", daemon=True)
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise self._error

    @property
    def version(self) -> int:
        with self._lock:
            return self._version

    def publish(self, version: int, state: Mapping[str, Any], learner_step: int = 0,
                env_steps: float = 0.0) -> None:
        arrays = state_dict_to_numpy(state)
        frames = wire.encode(Kind.WEIGHTS, config_hash=self.config_hash, weights_version=version,
                             meta={"learner_step": int(learner_step),
                                   "env_steps": int(env_steps)}, arrays=arrays)
        wire.weights_from_message(wire.decode(frames))  # refuse here what a client would refuse
        with self._lock:
            self._frames, self._version, self._dirty = frames, version, True

    def _serve(self) -> None:
        try:
            router = self._ctx.socket(zmq.ROUTER)
            configure_socket(router, max_msg=1024 * 1024)  # requests are small
            router.setsockopt(zmq.ROUTER_MANDATORY, 1)
            self.security.configure_server(router, self.bind)
            router.bind(self.bind)
            pub = self._ctx.socket(zmq.PUB)
            configure_socket(pub, max_msg=1024 * 1024, hwm=10)
            self.security.configure_server(pub, self.announce_bind)  # ZAP covers PUB too
            pub.bind(self.announce_bind)
            announce_port = int(pub.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1])
        except BaseException as e:  # noqa: BLE001 - handed to the constructor
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        last_announce = 0.0
        poller = zmq.Poller()
        poller.register(router, zmq.POLLIN)
        try:
            while not self._stop.is_set():
                if poller.poll(20):
                    try:
                        self._handle(router, announce_port)
                    except Exception as e:  # noqa: BLE001 - one bad request must not end serving
                        # a bug or an unforeseen input in one request: counted and logged, and
                        # the loop serves the next one (its client asks again on its timeout)
                        self.handler_errors += 1
                        if self.handler_errors == 1 or self.handler_errors % 100 == 0:
                            _log.error("weights server: request handler failed (%d so far): "
                                       "%s: %s", self.handler_errors, type(e).__name__, e)
                with self._lock:
                    dirty, version = self._dirty, self._version
                    self._dirty = False
                now = time.monotonic()
                if version > 0 and (dirty or now - last_announce >= self.reannounce_s):
                    pub.send_multipart(wire.weights_announce_frames(version, self.config_hash))
                    last_announce = now
        finally:
            router.close(0)
            pub.close(0)

    def _handle(self, router: zmq.Socket, announce_port: int) -> None:
        while True:
            try:
                parts = router.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            ident, frames = parts[0].bytes, parts[1:]
            try:
                msg = wire.decode(frames, expect={Kind.HELLO, Kind.WEIGHTS_REQUEST},
                                  config_hash=self.config_hash)
            except WireError as err:
                self.rejects.reject(err, ident.hex())
                self._reply(router, ident, wire.error_frames_for(err, config_hash=self.config_hash))
                continue
            with self._lock:
                frames_out, version = self._frames, self._version
            if msg.kind is Kind.HELLO:
                reply = wire.encode(Kind.HELLO_OK, config_hash=self.config_hash,
                                    weights_version=version,
                                    meta={"announce_port": announce_port})
            else:
                self.requests += 1
                if frames_out is not None and version > msg.meta["have_version"]:
                    reply, self.sent = frames_out, self.sent + 1
                else:
                    reply = wire.weights_announce_frames(version, self.config_hash)
            self._reply(router, ident, reply)

    @staticmethod
    def _reply(router: zmq.Socket, ident: bytes, frames: list[Any]) -> None:
        try:
            router.send_multipart([ident, *frames], copy=False)
        except zmq.ZMQError:  # EHOSTUNREACH: the peer went away; it will ask again
            pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


class WeightsClient:
    """An actor's view of the learner's weights: shm slot if given, else TCP fetch.

    `poll()` never blocks for long: it returns a snapshot newer than the last one returned, or
    None. Over TCP a fetch is sent after an announce of a newer version, and every `poll_s`
    seconds regardless (an announce can be lost: slow joiner, reconnect).
    """

    def __init__(self, learner_addr: str | None, config_hash: str, run_id: str,
                 manifest: WeightsManifest, shm_name: str | None = None, poll_s: float = 3.0,
                 log: Callable[[str], None] = say,
                 security: SecurityConfig | None = None) -> None:
        self.config_hash, self.run_id, self.manifest = config_hash, run_id, manifest
        self.shm_name, self.poll_s, self.log = shm_name, poll_s, log
        self.security = security or NO_SECURITY
        self._handshake: HandshakeWatch | None = None
        self._waiting_logged = 0.0
        self.have = -1
        self._shm: ShmWeightsReader | None = None
        self._shm_tried = 0.0
        self._shm_checked = 0.0  # last look whether the slot was replaced
        self._ctx = zmq.Context.instance()
        self._dealer: zmq.Socket | None = None
        self._sub: zmq.Socket | None = None
        self._addr = learner_addr
        self._hello_sent = 0.0
        self._hello_ok = False
        self._last_request = 0.0
        self._request_outstanding = False
        self._announced = -1
        self.fatal: str | None = None  # set when the learner refused us (config mismatch)
        if learner_addr and not shm_name:
            self._dealer = self._ctx.socket(zmq.DEALER)
            configure_socket(self._dealer)
            try:
                self.security.configure_client(self._dealer)
            except BaseException:
                self._dealer.close(0)
                raise
            # Watched for the client's life: a key the learner's allowlist lacks is fatal.
            self._handshake = HandshakeWatch(self._dealer, f"the learner at {learner_addr}",
                                             self.security)
            self._dealer.connect(learner_addr)
            self._send_hello()

    # -- shm ---------------------------------------------------------------------------------
    def _poll_shm(self) -> WeightsSnapshot | None:
        if self._shm is None:
            now = time.monotonic()
            if now - self._shm_tried < 0.5:
                return None
            self._shm_tried = now
            try:
                self._shm = ShmWeightsReader(self.shm_name, self.manifest)
            except (FileNotFoundError, SlotNotReady):  # not there yet, or being replaced
                return None
        now = time.monotonic()
        if now - self._shm_checked >= 0.5:  # a stat twice a second, not one per move
            self._shm_checked = now
            if self._shm.stale:  # the learner restarted: its new slot is another segment
                self._shm.close()
                self._shm = None
                return None
        return self._shm.read(self.have)

    # -- tcp ---------------------------------------------------------------------------------
    def _send_hello(self) -> None:
        self._dealer.send_multipart(wire.hello_frames("actor", self.run_id, self.config_hash))
        self._hello_sent = time.monotonic()

    def _request(self) -> None:
        self._dealer.send_multipart(wire.weights_request_frames(self.have, self.run_id,
                                                                self.config_hash))
        self._last_request = time.monotonic()
        self._request_outstanding = True

    def _poll_tcp(self) -> WeightsSnapshot | None:
        now = time.monotonic()
        got: WeightsSnapshot | None = None
        if self._handshake is not None and self.fatal is None:
            denied = self._handshake.poll()
            if denied:
                self.fatal = denied
                self.log(f"weights: {denied}")
        while True:
            try:
                frames = self._dealer.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                break
            try:
                msg = wire.decode(frames, expect={Kind.HELLO_OK, Kind.WEIGHTS,
                                                  Kind.WEIGHTS_ANNOUNCE, Kind.ERROR})
            except WireError as err:
                self.log(f"weights: refused a message from the learner: {err}")
                continue
            if msg.kind is Kind.ERROR:
                self.log(f"weights: learner refused us: {msg.meta['code']}: {msg.meta['text']}")
                if msg.meta["code"] == "config_mismatch":
                    self.fatal = msg.meta["text"]
                continue
            if msg.config_hash != self.config_hash:
                self.fatal = f"learner runs config {msg.config_hash}, this actor {self.config_hash}"
                continue
            if msg.kind is Kind.HELLO_OK:
                if not self._hello_ok:
                    self._hello_ok = True
                    self._connect_sub(int(msg.meta["announce_port"]))
                self._announced = max(self._announced, msg.weights_version)
            elif msg.kind is Kind.WEIGHTS_ANNOUNCE:
                self._request_outstanding = False
                self._announced = max(self._announced, msg.weights_version)
            else:
                self._request_outstanding = False
                version, tensors = wire.weights_from_message(msg)
                if version > max(self.have, got.version if got else -1):
                    step = int(msg.meta.get("learner_step", 0) or 0)
                    env = msg.meta.get("env_steps")
                    got = WeightsSnapshot(version, step, {k: np.array(v) for k, v in tensors.items()},
                                          source="tcp", env_steps=float(env) if isinstance(
                                              env, (int, float)) else float("nan"))
        if self._sub is not None:
            while True:
                try:
                    frames = self._sub.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                try:
                    msg = wire.decode(frames, expect={Kind.WEIGHTS_ANNOUNCE},
                                      config_hash=self.config_hash)
                except WireError:
                    continue
                self._announced = max(self._announced, msg.weights_version)
        if not self._hello_ok and now - self._hello_sent > self.poll_s:
            if now - self._waiting_logged > 60.0 and self._handshake is not None:
                if self._waiting_logged:  # not on the first resend: the learner may be starting
                    self.log(f"weights: no answer from the learner at {self._addr} yet"
                             f"{self._handshake.timeout_hint()}")
                self._waiting_logged = now
            self._send_hello()
        have = max(self.have, got.version if got else -1)
        stale = self._request_outstanding and now - self._last_request > 2 * self.poll_s
        if self._hello_ok and (not self._request_outstanding or stale) and (
                self._announced > have or now - self._last_request > self.poll_s):
            self._request()
        return got

    def _connect_sub(self, port: int) -> None:
        host = urlsplit(self._addr).hostname
        self._sub = self._ctx.socket(zmq.SUB)
        configure_socket(self._sub, max_msg=64 * 1024, hwm=10)
        self.security.configure_client(self._sub)
        self._sub.setsockopt(zmq.SUBSCRIBE, b"")
        self._sub.connect(f"tcp://{host}:{port}")

    # -- both --------------------------------------------------------------------------------
    def poll(self) -> WeightsSnapshot | None:
        """A snapshot newer than any returned before, or None."""
        snap = self._poll_shm() if self.shm_name else self._poll_tcp()
        if snap is not None and snap.version > self.have:
            self.have = snap.version
            return snap
        return None

    def close(self) -> None:
        if self._shm is not None:
            self._shm.close()
        if self._handshake is not None:
            self._handshake.close()
        for s in (self._dealer, self._sub):
            if s is not None:
                s.close(0)
