"""What every command module shares and nothing else: the user-facing error and the scenario
argument's parsing. Command modules import this, never ``moddec.cli`` (which imports them)."""

from __future__ import annotations

import click


class ModdecError(click.ClickException):
    """A user-facing error: printed as one line, exit code 2, no traceback."""

    exit_code = 2


def scenario_list(name: str, speed: float | None = None):
    """The scenario configurations a ``--scenario`` value names: NAME (every speed sub-environment),
    NAME@SPEED, or 'all'; an unknown name is a ModdecError listing the valid ones."""
    from moddec.common.scenarios import all_variants, get_scenario

    try:
        if name == "all":
            return all_variants()
        cfg = get_scenario(name)
        if speed is not None:
            return [cfg.variant(speed)]
        if "@" in name or not cfg.speed_envs:
            return [cfg]
        return [cfg.variant(v) for v in cfg.speed_envs]
    except (KeyError, ValueError) as e:
        raise ModdecError(str(e).strip('"')) from None
