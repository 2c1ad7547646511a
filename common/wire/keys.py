"""Every Zenoh key expression moddec uses, in one place (documented in proto/README.md).

    moddec/<run>/traj/<actor>          trajectory chunks, actor -> learner, recorder
    moddec/<run>/weights               weights pushed after every update; also the learner's queryable
    moddec/<run>/heartbeat/<actor>     actor progress, -> watchdog, recorder
    moddec/<run>/alive/<actor>         liveliness token of a running actor
    moddec/<run>/alive/learner         liveliness token of the learner
    moddec/<run>/status/<service>      status put on change and served by a queryable (learner, watchdog)
    moddec/<run>/events/<source>       events (starts, deaths, hangs, restarts, resumes)
    moddec/<run>/updates               what each update consumed (for replay)
    moddec/<run>/acks                  the learner's acknowledgements of chunks, -> actors
    moddec/<run>/control/<target>      commands: learner, actors, or one actor id
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


def check_name(kind: str, name: str) -> str:
    if not _NAME.match(name):
        raise ValueError(f"{kind} {name!r} may contain only letters, digits, '_', '-' and '.' (it becomes part of a key)")
    return name


DEFAULT_RUN = "default"   # the run id of every service that is given none


@dataclass(frozen=True)
class Keys:
    run: str

    def __post_init__(self) -> None:
        check_name("run id", self.run)

    @property
    def root(self) -> str:
        return f"moddec/{self.run}"

    def traj(self, actor: str = "*") -> str:
        return f"{self.root}/traj/{actor}"

    @property
    def weights(self) -> str:
        return f"{self.root}/weights"

    def heartbeat(self, actor: str = "*") -> str:
        return f"{self.root}/heartbeat/{actor}"

    def alive(self, name: str = "*") -> str:
        return f"{self.root}/alive/{name}"

    def status(self, service: str = "*") -> str:
        return f"{self.root}/status/{service}"

    def events(self, source: str = "*") -> str:
        return f"{self.root}/events/{source}"

    @property
    def updates(self) -> str:
        return f"{self.root}/updates"

    @property
    def acks(self) -> str:
        return f"{self.root}/acks"

    def control(self, target: str = "*") -> str:
        return f"{self.root}/control/{target}"

    def last_segment(self, key: str) -> str:
        return str(key).rsplit("/", 1)[-1]
