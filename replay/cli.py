"""`lucidzero replay`: the command line of the replay server (replay/server.py).

    lucidzero replay --run-dir runs/R [--bind tcp://127.0.0.1:5555] [--fsync always|none]
                     [--log-file-mb 64] [--preset P --config F --set k=v]
                     [--keys DIR | --insecure]
"""

from __future__ import annotations

import argparse
import json
import signal
from pathlib import Path

from replay.server import DEFAULT_BIND, ReplayServer
from shared.config import ConfigError, RunConfig, config_from_dict, load_config
from shared.envs import make_spec
from shared.logs import say, setup
from shared.security import SecurityConfig, add_security_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bind", default=DEFAULT_BIND, help=f"endpoint to bind (default {DEFAULT_BIND})")
    p.add_argument("--run-dir", required=True,
                   help="run directory: config.json is read from it, the log goes to replay/")
    p.add_argument("--preset", default=None,
                   help="config preset (default: read <run-dir>/config.json); then written there "
                        "if absent")
    p.add_argument("--config", help="TOML file of overrides (with --preset)")
    p.add_argument("--set", dest="sets", action="append", default=[],
                   metavar="SECTION.FIELD=VALUE", help="override one field (with --preset)")
    p.add_argument("--fsync", choices=["always", "none"], default="always",
                   help="fsync the log before each ack (always) or leave it to the OS (none)")
    p.add_argument("--log-file-mb", type=float, default=64.0, help="rotate log files at this size")
    p.add_argument("--stats-every", type=float, default=10.0,
                   help="seconds between rows of <run-dir>/replay_stats.csv")
    add_security_arguments(p)


def _resolve_config(args: argparse.Namespace) -> RunConfig:
    run_dir = Path(args.run_dir)
    path = run_dir / "config.json"
    stored = None
    if path.exists():
        try:
            stored = config_from_dict(json.loads(path.read_text())["config"])
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"{path} is not a LucidZero config.json: {e}") from None
    if args.preset is None:
        if args.config or args.sets:
            raise ConfigError("--config and --set change a preset: give --preset too (without "
                              "it the run's config.json is used as it is)")
        if stored is None:
            raise ConfigError(f"{path} does not exist; give --preset (and --config/--set) or "
                              f"start the run with a command that writes it")
        return stored
    cfg = load_config(args.preset, args.config, args.sets)
    if stored is None:
        cfg.write(run_dir)
    elif stored.config_hash() != cfg.config_hash():
        raise ConfigError(f"{path} holds config {stored.config_hash()}, the flags give "
                          f"{cfg.config_hash()}; drop the flags or use another run directory")
    return cfg


def run(args: argparse.Namespace) -> int:
    setup("replay")
    security = SecurityConfig.from_args(args)
    security.check_bind(args.bind)  # before the config is written or the log is read
    cfg = _resolve_config(args)
    spec = make_spec(cfg.env)
    server = ReplayServer(cfg, spec, args.bind, args.run_dir, fsync=args.fsync,
                          log_file_bytes=max(1, int(args.log_file_mb * (1 << 20))),
                          stats_every_s=args.stats_every, security=security)

    def on_signal(signum, frame):  # noqa: ARG001
        server.stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    lim = server.limiter
    say(f"listening on {server.address} (config {server.config_hash}, capacity "
        f"{server.buffer.capacity} transitions, limiter {lim.samples_per_insert:g} samples/"
        f"insert, min size {lim.min_size_to_sample}, error buffer {lim.error_buffer:g}; "
        f"{server.security_mode}: {security.describe()})")
    try:
        server.serve_forever()
    finally:
        server.close()
    s = server.stats()
    say(f"stopped: {s['replay/segments_stored']} segments stored, "
        f"{s['replay/transitions']} transitions held, {s['replay/rejected/total']} refused")
    return 0
