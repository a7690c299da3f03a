"""`lucidzero keys`: CURVE key pairs for a run whose roles live on several hosts.

    lucidzero keys --out KEYS [--name NAME] [--clients N]

Writes one directory per host, each to be copied to that host and given to its roles as
`--keys DIR` (layout in shared/security.py):

    KEYS/server/           the learner+replay host (made once; kept when the command runs again)
        server.key           server public key
        server.key_secret    server secret key (mode 0600)
        client.key           this host's own client pair: the learner's replay client and any
        client.key_secret    actors or evaluator on this host connect over CURVE too
        allowed/             the allowlist: public keys of every client host (server-host.key,
                             NAME.key, ...); a client whose key is not here gets nothing through
    KEYS/NAME/             an actor host (NAME-1 .. NAME-N with --clients N)
        server.key           the server's public key (to check it is talking to our server)
        client.key           its key pair
        client.key_secret

Running it again on the same KEYS adds client hosts (and allowlists them; restart the server to
load them); a name that exists is refused. To revoke a host, delete its allowed/NAME.key and
restart the learner and replay. Files are zmq certificates (Z85), as
`zmq.auth.create_certificates` writes them, readable with `zmq.auth.load_certificate`.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import sys
from pathlib import Path

import zmq

from shared.security import (
    ALLOWLIST,
    CLIENT_PUBLIC,
    CLIENT_SECRET,
    SERVER_PUBLIC,
    SERVER_SECRET,
)

SERVER_DIR = "server"
SERVER_HOST_CLIENT = "server-host"  # the allowlist name of the server host's own client pair
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")

_PUBLIC_BANNER = """#   ****  Generated on {now} by lucidzero keys  ****
#   ZeroMQ CURVE Public Certificate ({what})
#   Copy it where it is needed; it is not a secret.

"""
_SECRET_BANNER = """#   ****  Generated on {now} by lucidzero keys  ****
#   ZeroMQ CURVE **Secret** Certificate ({what})
#   DO NOT PROVIDE THIS FILE TO OTHER USERS nor change its permissions.

"""


def write_key_file(path: Path, public: bytes, secret: bytes | None, what: str) -> None:
    """One certificate in zmq's format; a secret one is created with mode 0600 (and refused
    if the file exists, so a key is never overwritten by accident)."""
    now = datetime.datetime.now().isoformat(timespec="seconds")
    banner = (_SECRET_BANNER if secret else _PUBLIC_BANNER).format(now=now, what=what)
    text = banner + f"metadata\n    name = \"{what}\"\ncurve\n    public-key = \"{public.decode()}\"\n"
    if secret:
        text += f"    secret-key = \"{secret.decode()}\"\n"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if secret else 0o644)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)


def _keypair_into(d: Path, public_name: str, secret_name: str, what: str) -> bytes:
    public, secret = zmq.curve_keypair()
    write_key_file(d / public_name, public, None, what)
    write_key_file(d / secret_name, public, secret, what)
    return public


def _copy_public(src: Path, dst: Path) -> None:
    fd = os.open(dst, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(src.read_text(encoding="utf-8"))


def make_server(out: Path) -> Path:
    """KEYS/server: the server pair, the host's own client pair, the allowlist with it."""
    d = out / SERVER_DIR
    d.mkdir(mode=0o700, parents=True)
    (d / ALLOWLIST).mkdir(mode=0o755)
    _keypair_into(d, SERVER_PUBLIC, SERVER_SECRET, "server")
    _keypair_into(d, CLIENT_PUBLIC, CLIENT_SECRET, SERVER_HOST_CLIENT)
    _copy_public(d / CLIENT_PUBLIC, d / ALLOWLIST / f"{SERVER_HOST_CLIENT}.key")
    return d


def make_client(out: Path, name: str) -> Path:
    """KEYS/NAME: the server's public key and a new client pair, allowlisted on the server."""
    server = out / SERVER_DIR
    allowed = server / ALLOWLIST / f"{name}.key"
    d = out / name
    if d.exists() or allowed.exists():
        raise FileExistsError(f"{d if d.exists() else allowed} exists: pick another --name")
    d.mkdir(mode=0o700)
    _copy_public(server / SERVER_PUBLIC, d / SERVER_PUBLIC)
    _keypair_into(d, CLIENT_PUBLIC, CLIENT_SECRET, name)
    _copy_public(d / CLIENT_PUBLIC, allowed)
    return d


def make_keys(out: Path, name: str = "client", clients: int | None = None) -> dict:
    """The server directory (if absent) and the client directories; returns what was made."""
    names = [name] if clients is None else [f"{name}-{k}" for k in range(1, clients + 1)]
    for n in names:
        if not _NAME.match(n) or n == SERVER_DIR:
            raise ValueError(f"client name {n!r}: use letters, digits, '.', '_' or '-' (not "
                             f"'{SERVER_DIR}')")
    out.mkdir(parents=True, exist_ok=True)
    made_server = not (out / SERVER_DIR).exists()
    if made_server:
        make_server(out)
    elif not (out / SERVER_DIR / SERVER_SECRET).is_file():
        raise FileNotFoundError(f"{out / SERVER_DIR} exists without {SERVER_SECRET}")
    for n in names:  # refuse before writing any
        if (out / n).exists() or (out / SERVER_DIR / ALLOWLIST / f"{n}.key").exists():
            raise FileExistsError(f"{out / n} exists: pick another --name")
    dirs = [make_client(out, n) for n in names]
    return {"server": str(out / SERVER_DIR), "server_created": made_server,
            "clients": [str(d) for d in dirs],
            "allowed": sorted(p.name for p in (out / SERVER_DIR / ALLOWLIST).glob("*.key"))}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="directory of the run's keys (made if absent)")
    p.add_argument("--name", default="client",
                   help="name of the client host's key pair (default client); its directory "
                        "is OUT/NAME and its public key OUT/server/allowed/NAME.key")
    p.add_argument("--clients", type=int, default=None, metavar="N",
                   help="make N client pairs, NAME-1 .. NAME-N, instead of one named NAME")


def run(args: argparse.Namespace) -> int:
    if args.clients is not None and args.clients < 1:
        print("lucidzero keys: --clients must be at least 1", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        made = make_keys(out, args.name, args.clients)
    except (ValueError, OSError) as e:
        print(f"lucidzero keys: {e}", file=sys.stderr)
        return 2
    server = made["server"]
    print(f"[keys] {'made' if made['server_created'] else 'kept'} {server}/: copy it to the "
          f"learner+replay host and give its roles --keys {server}")
    for d in made["clients"]:
        print(f"[keys] made {d}/: copy it to one actor host and give its actors --keys <copy>")
    print(f"[keys] allowlist {server}/{ALLOWLIST}/: {', '.join(made['allowed'])} (restart the "
          f"learner and replay after adding keys)")
    print(json.dumps(made))
    return 0
