"""Opening Zenoh sessions the same way everywhere: multicast scouting off, explicit endpoints,
clients that wait and retry for their router instead of failing at once."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_ENDPOINTS = (DEFAULT_ENDPOINT,)   # where clients connect unless told otherwise
ROUTER_ENV = "MODDEC_ROUTER"         # endpoint(s), comma-separated, overriding the default
ZENOH_CONFIG_ENV = "MODDEC_ZENOH_CONFIG"  # a Zenoh JSON5 config file merged first (TLS, authentication)


@dataclass(frozen=True)
class SessionConfig:
    mode: str = "client"                 # client (actors, learner...) or router
    connect: tuple[str, ...] = ()        # default: $MODDEC_ROUTER or DEFAULT_ENDPOINT (clients)
    listen: tuple[str, ...] = ()         # routers: where to listen
    config_file: str | None = None       # a Zenoh config file for what moddec does not set (TLS, users)
    # clients: give up on the router after this long (None: wait). 60 s rather than waiting forever: a
    # service whose router is not there says so and exits (status 2) instead of hanging silently
    connect_timeout_s: float | None = field(default=60.0, metadata={
        "help": "Give up on the router after this many seconds (exit status 2 with a message)."})

    def endpoints(self) -> tuple[str, ...]:
        if self.connect:
            return self.connect
        env = os.environ.get(ROUTER_ENV, "")
        return tuple(e.strip() for e in env.split(",") if e.strip()) or DEFAULT_ENDPOINTS


def zenoh_config(cfg: SessionConfig) -> zenoh.Config:
    path = cfg.config_file or os.environ.get(ZENOH_CONFIG_ENV)
    if path:
        if not Path(path).is_file():
            raise FileNotFoundError(f"Zenoh config file {path} not found")
        zc = zenoh.Config.from_file(path)
    else:
        zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(cfg.mode))
    zc.insert_json5("scouting/multicast/enabled", "false")
    if cfg.mode == "router":
        zc.insert_json5("listen/endpoints", json.dumps(list(cfg.listen or (DEFAULT_ENDPOINT,))))
        if cfg.connect:
            zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    else:
        zc.insert_json5("connect/endpoints", json.dumps(list(cfg.endpoints())))
        timeout = -1 if cfg.connect_timeout_s is None else int(cfg.connect_timeout_s * 1000)
        zc.insert_json5("connect/timeout_ms", str(timeout))   # wait for the router instead of failing at once
        zc.insert_json5("connect/exit_on_failure", "false")
        zc.insert_json5("connect/retry", "{period_init_ms: 200, period_max_ms: 2000, period_increase_factor: 2}")
    return zc


@dataclass(frozen=True)
class RouterConfig:
    """``moddec router``: a Zenoh router in Python."""
    listen: tuple[str, ...] = field(default=(DEFAULT_ENDPOINT,), metadata={
        "help": "Endpoint(s) to listen on (tcp/0.0.0.0:7447 for other hosts)."})
    config_file: str | None = None


class RouterUnreachable(ConnectionError):
    pass


def open_session(cfg: SessionConfig = SessionConfig()) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(cfg))
    except zenoh.ZError as e:
        if cfg.mode != "router" and "Unable to connect" in str(e):
            raise RouterUnreachable(f"cannot reach the router at {', '.join(cfg.endpoints())} within "
                                    f"{cfg.connect_timeout_s:g} s (is it running? see MODDEC_ROUTER)") from None
        raise
