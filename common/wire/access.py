"""Who may say what on a run's keys, for a run that spans hosts: Zenoh's user/password
authentication and access-control rules, enforced by the router.

Every process logs in with its own user; the router refuses a client without valid credentials.
Its access-control list denies by default and allows:

- everyone (every user in the dictionary): subscribing, querying, replying and watching liveliness
  anywhere under ``moddec/<run>/``, and receiving whatever the router delivers there;
- each actor: putting only on its own ``traj/<actor>`` and ``heartbeat/<actor>`` and holding only
  its own ``alive/<actor>`` token;
- the learner: ``weights``, ``updates``, ``acks``, ``status/learner``, ``events/learner`` and the stop
  command to ``control/actors``, the ``weights`` and ``status/learner`` queryables, ``alive/learner``;
- the watchdog: ``events/watchdog``, ``status/watchdog`` and its queryable, commands to actors;
- the recorder: reading, and its ``status/recorder`` queryable; the operator (``moddec status``, commands): ``control/**``.

So a stranger cannot connect, and a credentialed actor cannot publish chunks under another actor's
key, forge weights, or answer weight queries. ``write_access_files`` writes the password dictionary,
the router's configuration and one client configuration per user (``--zenoh-config`` of each
process); they are secrets (mode 0600).
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from moddec.common.wire.keys import Keys, check_name

# message kinds whose ingress the per-user rules grant; everything else an authenticated user may do
OWNED = ("put", "delete", "declare_queryable", "liveliness_token")
READ = ("declare_subscriber", "query", "reply", "liveliness_query", "declare_liveliness_subscriber")
SERVICES = ("learner", "watchdog", "recorder", "operator")


@dataclass(frozen=True)
class Grant:
    """What one user may originate: puts (and deletes), queryables, liveliness tokens."""
    put: tuple[str, ...] = ()
    queryable: tuple[str, ...] = ()
    token: tuple[str, ...] = ()


def grants(run: str, actors: tuple[str, ...]) -> dict[str, Grant]:
    """Each user's grant on the run's keys: the actors by their ids, then the services."""
    k = Keys(run)
    out = {a: Grant(put=(k.traj(check_name("actor id", a)), k.heartbeat(a)), token=(k.alive(a),)) for a in actors}
    clash = set(actors) & set(SERVICES)
    if clash:
        raise ValueError(f"actor id(s) {sorted(clash)} are taken by services ({', '.join(SERVICES)})")
    out["learner"] = Grant(put=(k.weights, k.updates, k.acks, k.status("learner"), k.events("learner"), k.control("actors")),
                           queryable=(k.weights, k.status("learner")), token=(k.alive("learner"),))
    out["watchdog"] = Grant(put=(k.events("watchdog"), k.status("watchdog"), f"{k.root}/control/**"),
                            queryable=(k.status("watchdog"),))
    out["recorder"] = Grant(queryable=(k.status("recorder"),))
    out["operator"] = Grant(put=(f"{k.root}/control/**",))
    return out


def router_access(run: str, users: dict[str, Grant]) -> dict:
    """The router's ``access_control`` section for these users and grants."""
    everything = [f"moddec/{run}/**"]
    rules = [
        {"id": "read", "messages": list(READ), "flows": ["ingress", "egress"], "permission": "allow",
         "key_exprs": everything},
        {"id": "deliver", "messages": list(OWNED), "flows": ["egress"], "permission": "allow", "key_exprs": everything},
    ]
    subjects = [{"id": "everyone", "usernames": sorted(users)}]
    policies = [{"id": "everyone", "rules": ["read", "deliver"], "subjects": ["everyone"]}]
    for user, g in sorted(users.items()):
        mine = []
        for kind, messages, keys in (("put", ["put", "delete"], g.put), ("queryable", ["declare_queryable"], g.queryable),
                                     ("token", ["liveliness_token"], g.token)):
            if keys:
                rules.append({"id": f"{user}-{kind}", "messages": messages, "flows": ["ingress"], "permission": "allow",
                              "key_exprs": list(keys)})
                mine.append(f"{user}-{kind}")
        subjects.append({"id": f"user-{user}", "usernames": [user]})
        if mine:
            policies.append({"id": f"user-{user}", "rules": mine, "subjects": [f"user-{user}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def write_access_files(out: Path, run: str, actors: tuple[str, ...], router_password: str | None = None) -> dict[str, Path]:
    """``users.txt`` (user:password per line), ``router.json5`` and ``<user>.json5`` for every user,
    in ``out``; returns the paths by name. New random passwords each time."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    users = grants(run, tuple(actors))
    passwords = {u: secrets.token_urlsafe(18) for u in users}
    paths = {"users": out / "users.txt", "router": out / "router.json5"}
    _secret(paths["users"], "".join(f"{u}:{p}\n" for u, p in sorted(passwords.items())))
    router = {"transport": {"auth": {"usrpwd": {"user": "router", "password": router_password or secrets.token_urlsafe(18),
                                                "dictionary_file": str(paths["users"].resolve())}}},
              "access_control": router_access(run, users)}
    _secret(paths["router"], json.dumps(router, indent=1))
    for user, password in passwords.items():
        paths[user] = out / f"{user}.json5"
        _secret(paths[user], json.dumps({"transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}, indent=1))
    return paths


def _secret(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
