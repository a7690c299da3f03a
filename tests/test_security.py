"""CURVE on cross-host sockets (shared/security.py, `lucidzero keys`).

The key command and the loopback rule run anywhere. The end-to-end checks bind a real
non-loopback address: a veth pair between two network namespaces this test makes (10.77.0.1 in
one, 10.77.0.2 in the other; tests/netns_util.py), with the replay server and a weights server
in the first and the clients in the second; they skip, saying why, where namespaces cannot be
made (not root).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq
import zmq.auth
from netns_util import NetnsPair, skip_reason

from launch.cli import main as cli_main
from replay.client import ReplayClient
from replay.server import ReplayServer
from shared.config import preset
from shared.envs import make_spec
from shared.keys import write_key_file
from shared.security import SecurityConfig, SecurityError, is_loopback

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
       "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}


def _make_keys(out: Path, *args: str) -> dict:
    return json.loads(_cli("keys", "--out", str(out), *args).stdout.strip().splitlines()[-1])


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launch.cli", *args], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


def _stranger(keys: Path, out: Path) -> Path:
    """A client directory with the right server key but a pair no allowlist holds."""
    out.mkdir()
    shutil.copy(keys / "server" / "server.key", out / "server.key")
    public, secret = zmq.curve_keypair()
    write_key_file(out / "client.key", public, None, "stranger")
    write_key_file(out / "client.key_secret", public, secret, "stranger")
    return out


# ----------------------------------------------------------------------------------------------
# Keys and the rule
# ----------------------------------------------------------------------------------------------


def test_keys_command_writes_one_directory_per_host(tmp_path, capsys):
    out = tmp_path / "keys"
    assert cli_main(["keys", "--out", str(out), "--name", "actors", "--clients", "2"]) == 0
    printed = capsys.readouterr().out
    assert f"--keys {out}/server" in printed and "actors-1" in printed
    server, c1, c2 = out / "server", out / "actors-1", out / "actors-2"
    server_pub, server_sec = zmq.auth.load_certificate(server / "server.key_secret")
    assert zmq.auth.load_certificate(server / "server.key") == (server_pub, None)
    for d in (server, c1, c2):  # every host: its own pair, secrets readable by the owner only
        pub, sec = zmq.auth.load_certificate(d / "client.key_secret")
        assert len(pub) == len(sec) == 40  # Z85 of 32 bytes
        assert zmq.auth.load_certificate(d / "client.key")[0] == pub
        assert (d / "client.key_secret").stat().st_mode & 0o777 == 0o600
    assert (server / "server.key_secret").stat().st_mode & 0o777 == 0o600
    for d in (c1, c2):  # clients get the server's public key, never its secret
        assert zmq.auth.load_certificate(d / "server.key") == (server_pub, None)
        assert not (d / "server.key_secret").exists()
    allowed = zmq.auth.load_certificates(server / "allowed")
    expect = {zmq.auth.load_certificate(d / "client.key")[0] for d in (server, c1, c2)}
    assert set(allowed) == expect
    assert sorted(p.name for p in (server / "allowed").iterdir()) == \
        ["actors-1.key", "actors-2.key", "server-host.key"]

    # Again: the server keys are kept, one more host is added and allowlisted; a name taken
    # is refused (exit 2) and nothing is overwritten.
    assert cli_main(["keys", "--out", str(out), "--name", "gpu-box"]) == 0
    assert zmq.auth.load_certificate(server / "server.key_secret") == (server_pub, server_sec)
    assert (server / "allowed" / "gpu-box.key").exists()
    before = (c1 / "client.key_secret").read_bytes()
    assert cli_main(["keys", "--out", str(out), "--name", "actors", "--clients", "1"]) == 2
    assert "exists" in capsys.readouterr().err
    assert (c1 / "client.key_secret").read_bytes() == before


@pytest.mark.parametrize("endpoint,loopback", [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.3.4.5:*", True), ("tcp://localhost:1", True),
    ("tcp://[::1]:5555", True), ("ipc:///tmp/lz.sock", True), ("inproc://x", True),
    ("tcp://lo:5555", True), ("tcp://0.0.0.0:5555", False), ("tcp://*:5557", False),
    ("tcp://10.77.0.1:5555", False), ("tcp://eth0:5555", False), ("tcp://[::]:1", False),
    ("tcp://192.168.1.5:5555", False),
])
def test_which_endpoints_are_loopback(endpoint, loopback):
    assert is_loopback(endpoint) is loopback
    if loopback:
        assert SecurityConfig().check_bind(endpoint) == "loopback"
    else:
        with pytest.raises(SecurityError, match="refusing to bind"):
            SecurityConfig().check_bind(endpoint)
        assert SecurityConfig(insecure=True).check_bind(endpoint) == "insecure"


def test_loopback_needs_no_keys(tmp_path):
    from test_replay_server import acks_for, make_segment, serving

    cfg = preset("smoke")
    spec = make_spec(cfg.env)
    srv = ReplayServer(cfg, spec, "tcp://127.0.0.1:*", tmp_path, samples_per_insert=0,
                       min_size_to_sample=1, log=lambda s: None)
    assert srv.security_mode == "loopback"
    with serving(srv):
        c = ReplayClient(srv.address, "actor", cfg.config_hash(), "plain")
        c.send_segment(make_segment(spec, "plain", 0))
        assert acks_for(c, 1) == [(0, False)]
        c.close()


def test_keys_mean_curve_even_on_loopback_and_a_wrong_server_key_is_named(tmp_path):
    """Both ends decide by --keys alone (a server bound to 0.0.0.0 takes local clients on
    127.0.0.1 with the same rule); a client holding another server's public key is told which
    file to check."""
    from test_replay_server import acks_for, make_segment, serving

    from replay.client import ReplayError

    keys = tmp_path / "keys"
    _make_keys(keys, "--name", "a")
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    shutil.copy(keys / "a" / "client.key_secret", wrong / "client.key_secret")
    write_key_file(wrong / "server.key", zmq.curve_keypair()[0], None, "another server")
    cfg = preset("smoke")
    spec = make_spec(cfg.env)
    srv = ReplayServer(cfg, spec, "tcp://127.0.0.1:*", tmp_path / "run", samples_per_insert=0,
                       min_size_to_sample=1, log=lambda s: None,
                       security=SecurityConfig(keys / "server"))
    assert srv.security_mode == "curve"
    with serving(srv):
        c = ReplayClient(srv.address, "actor", cfg.config_hash(), "a",
                         security=SecurityConfig(keys / "a"))
        c.send_segment(make_segment(spec, "a", 0))
        assert acks_for(c, 1) == [(0, False)]
        c.close()
        with pytest.raises(ReplayError, match="server.key is its public key") as e:
            ReplayClient(srv.address, "actor", cfg.config_hash(), "w", hello_timeout_ms=2000,
                         security=SecurityConfig(wrong))
        assert e.value.code == "timeout" and str(wrong / "server.key") in str(e.value)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_non_loopback_bind_without_keys_is_refused_before_start(tmp_path):
    port = _free_port()
    addr = f"tcp://0.0.0.0:{port}"
    r = _cli("replay", "--run-dir", str(tmp_path / "r"), "--preset", "smoke", "--bind", addr)
    assert r.returncode == 2, r.stderr
    assert addr in r.stderr and "--keys" in r.stderr and "--insecure" in r.stderr
    assert not (tmp_path / "r").exists()  # refused before the run directory was touched
    # The learner refuses before it waits for a replay (none runs at that address).
    r = _cli("learner", "--preset", "smoke", "--run-dir", str(tmp_path / "l"), "--replay",
             "tcp://127.0.0.1:9", "--bind", f"tcp://*:{port}", timeout=120)
    assert r.returncode == 2 and f"tcp://*:{port}" in r.stderr, r.stdout + r.stderr
    # Keys without the server's files (an actor host's directory) are refused, naming them.
    keys = tmp_path / "keys"
    _make_keys(keys, "--name", "a")
    r = _cli("replay", "--run-dir", str(tmp_path / "r"), "--preset", "smoke", "--bind", addr,
             "--keys", str(keys / "a"))
    assert r.returncode == 2 and "server.key_secret" in r.stderr and "allowed" in r.stderr
    # An actor whose --keys lacks its pair is refused before it connects.
    (keys / "a" / "client.key_secret").unlink()
    r = _cli("actor", "--preset", "smoke", "--replay", "tcp://127.0.0.1:9", "--learner",
             "tcp://127.0.0.1:9", "--keys", str(keys / "a"), timeout=120)
    assert r.returncode == 2 and "client.key_secret" in r.stderr, r.stdout + r.stderr


# ----------------------------------------------------------------------------------------------
# End to end on a veth address, between two namespaces
# ----------------------------------------------------------------------------------------------

# Runs in ns2: one actor-like client of the replay and one of the weights server.
CLIENT = r'''
import json, sys, time
from pathlib import Path
import numpy as np
from shared.weights import WeightsClient, WeightsManifest
from replay.client import ReplayClient, ReplayError
from shared.config import load_config
from shared.envs import make_spec
from shared.security import SecurityConfig
from shared.types import Segment

replay, learner, keys, run_id = sys.argv[1:5]
sec = SecurityConfig(Path(keys) if keys != "-" else None)
cfg = load_config("smoke", sets=["replay.samples_per_insert=0"])  # the replay's --set
spec = make_spec(cfg.env)
out = {"run_id": run_id}
rows = 5
seg = Segment(run_id, 0, 0, 0, -1, np.zeros((rows, *spec.frame_shape), spec.frame_dtype),
              np.zeros(rows, np.int64), np.zeros(rows, np.float32),
              np.full((rows, spec.num_actions), 1 / spec.num_actions, np.float32),
              np.zeros(rows, np.float32), False, False)
try:
    # send_timeout 30 s: the HELLO waits for the CURVE handshake, which took over the 10 s
    # default once with two training runs and the suite on 2 cores
    c = ReplayClient(replay, "actor", cfg.config_hash(), run_id, hello_timeout_ms=5000,
                     send_timeout_ms=30_000, security=sec)
    c.send_segment(seg)
    out["acks"] = c.recv_acks(5000)
    out["stats"] = {k: v for k, v in c.stats().items() if k in (
        "replay/segments_stored", "replay/auth_denied")}
    c.close()
except ReplayError as e:
    out["replay_error"] = [e.code, str(e)]
if learner == "-":
    print(json.dumps(out))
    sys.exit(0)
man = WeightsManifest.from_state_dict({"w": np.zeros(4, np.float32)})
w = WeightsClient(learner, cfg.config_hash(), run_id, man, poll_s=0.3, log=lambda s: None,
                  security=sec)
end = time.monotonic() + 6
snap = None
while time.monotonic() < end and snap is None and w.fatal is None:
    snap = w.poll()
    time.sleep(0.01)
out["weights"] = None if snap is None else [snap.version, snap.tensors["w"].tolist()]
out["weights_fatal"] = w.fatal
out["announced"] = w._announced
w.close()
print(json.dumps(out))
'''

# Runs in ns1: a weights server holding version 1 = [0, 1, 2, 3].
WEIGHTS = r'''
import signal, sys, time
from pathlib import Path
import numpy as np
from shared.weights import WeightsServer
from shared.config import load_config
from shared.security import SecurityConfig

bind, keys = sys.argv[1:3]
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
cfg = load_config("smoke", sets=["replay.samples_per_insert=0"])  # the replay's config
srv = WeightsServer(bind, cfg.config_hash(), security=SecurityConfig(Path(keys)))
srv.publish(1, {"w": np.arange(4, dtype=np.float32)})
print("serving", flush=True)
while not stop:
    time.sleep(0.05)
srv.close()
print("requests", srv.requests, "sent", srv.sent, flush=True)
'''


def _wait_text(path: Path, text: str, proc: subprocess.Popen, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        body = path.read_text(errors="replace") if path.exists() else ""
        if text in body:
            return
        if proc.poll() is not None:
            raise AssertionError(f"exited {proc.returncode} before saying {text!r}:\n{body}")
        time.sleep(0.1)
    raise AssertionError(f"no {text!r} in {path} within {timeout_s} s")


@pytest.fixture(scope="module")
def netns():
    reason = skip_reason()
    if reason:
        pytest.skip(f"network namespaces unavailable: {reason}")
    with NetnsPair() as pair:
        yield pair


def test_curve_on_a_veth_address_allowlisted_keys_only(netns, tmp_path):
    keys = tmp_path / "keys"
    _make_keys(keys, "--name", "actor-host")
    stranger = _stranger(keys, tmp_path / "stranger")
    run_dir = tmp_path / "run"
    replay_addr = f"tcp://{netns.addr1}:5555"
    learner_addr = f"tcp://{netns.addr1}:5557"
    py = sys.executable
    replay = netns.popen(netns.ns1, py, "-m", "launch.cli", "replay", "--run-dir", str(run_dir),
                         "--preset", "smoke", "--bind", replay_addr, "--fsync", "none",
                         "--set", "replay.samples_per_insert=0", "--keys", str(keys / "server"),
                         log=tmp_path / "replay.log", env=ENV)
    (tmp_path / "weights.py").write_text(WEIGHTS)
    weights = netns.popen(netns.ns1, py, str(tmp_path / "weights.py"), learner_addr,
                          str(keys / "server"), log=tmp_path / "weights.log", env=ENV)
    (tmp_path / "client.py").write_text(CLIENT)
    _wait_text(tmp_path / "replay.log", "listening on", replay, 60)
    _wait_text(tmp_path / "weights.log", "serving", weights, 60)
    assert "curve: CURVE" in (tmp_path / "replay.log").read_text()

    def client(keys_dir: str, run_id: str) -> dict:
        r = netns.run(netns.ns2, py, str(tmp_path / "client.py"), replay_addr, learner_addr,
                      keys_dir, run_id, env=ENV, timeout=90)
        assert r.returncode == 0, r.stdout + r.stderr
        return json.loads(r.stdout.strip().splitlines()[-1])

    good = client(str(keys / "actor-host"), "allowed0")
    assert good["acks"] == [[0, False]]  # the segment went in over CURVE
    assert good["weights"] == [1, [0.0, 1.0, 2.0, 3.0]] and good["weights_fatal"] is None

    bad = client(str(stranger), "stranger")  # right server key, a pair no allowlist holds
    assert bad["replay_error"][0] == "auth_denied" and "allowlist" in bad["replay_error"][1]
    assert bad["weights"] is None and bad["announced"] == -1  # not even an announce
    assert "allowlist" in bad["weights_fatal"]
    plain = client("-", "plain")  # no keys at all: the mechanisms differ, nothing gets in
    assert plain["replay_error"][0] == "auth_denied" and "mechanism" in plain["replay_error"][1]
    assert plain["weights"] is None

    again = client(str(keys / "actor-host"), "allowed1")
    assert again["acks"] == [[0, False]]
    # Two segments stored, both from allowed clients; the stranger's ZAP denials were counted.
    assert again["stats"]["replay/segments_stored"] == 2
    assert again["stats"]["replay/auth_denied"] >= 1

    assert netns.stop(replay, 30) == 0
    assert netns.stop(weights, 30) == 0
    log = (tmp_path / "replay.log").read_text()
    assert "ZAP denied a CURVE client from 10.77.0.2" in log
    stranger_key = zmq.auth.load_certificate(stranger / "client.key")[0].decode()
    assert stranger_key in log
    assert "ZAP denied" in (tmp_path / "weights.log").read_text()

    from replay.log import SegmentLog
    from shared import wire

    stored = [wire.decode_segment(r.frames).actor_run_id
              for r in SegmentLog(run_dir / "replay").replay()]
    assert sorted(stored) == ["allowed0", "allowed1"]  # nothing from the stranger


def test_insecure_allows_a_plain_non_loopback_bind(netns, tmp_path):
    addr = f"tcp://{netns.addr1}:5565"
    replay = netns.popen(netns.ns1, sys.executable, "-m", "launch.cli", "replay", "--run-dir",
                         str(tmp_path / "run"), "--preset", "smoke", "--bind", addr,
                         "--fsync", "none", "--set", "replay.samples_per_insert=0", "--insecure",
                         log=tmp_path / "replay.log", env=ENV)
    _wait_text(tmp_path / "replay.log", "listening on", replay, 60)
    (tmp_path / "client.py").write_text(CLIENT)
    r = netns.run(netns.ns2, sys.executable, str(tmp_path / "client.py"), addr, "-", "-",
                  "plain", env=ENV, timeout=90)
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["acks"] == [[0, False]]
    assert netns.stop(replay, 30) == 0
    log = (tmp_path / "replay.log").read_text()
    assert "WITHOUT encryption or authentication (--insecure)" in log and addr in log
