"""One source for every default: each option of a service's command takes its default from the
service's typed config, and compose.yaml and .env.example, which restate some of them for
containers, say the same. Every compose service receives each setting its command reads."""

from __future__ import annotations

import re
from pathlib import Path

import click
import pytest
import yaml

from moddec.cli import main
from moddec.options import ConfigOption, config_default

ROOT = Path(__file__).resolve().parent.parent
SUBST = re.compile(r"\$\{(MODDEC_[A-Z_]+):-([^}]*)\}")
COMPOSE_ONLY = {"MODDEC_IMAGE", "MODDEC_BASE_IMAGE"}   # how compose builds and names the image, no option's


def _env_example() -> dict[str, str]:
    out = {}
    for line in (ROOT / ".env.example").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            key, _, value = line.partition("=")
            out[key.strip()] = value.strip()
    return out


def _compose() -> dict:
    return yaml.safe_load((ROOT / "compose.yaml").read_text())


def _options(command_name: str) -> dict[str, click.Option]:
    """The command's options by environment variable."""
    cmd = main.get_command(click.Context(main), command_name)
    return {p.envvar: p for p in cmd.params if isinstance(p, click.Option) and isinstance(p.envvar, str)}


def _default(option: click.Option, command_name: str):
    ctx = click.Context(main.get_command(click.Context(main), command_name))
    return option.get_default(ctx)


def _same(option: click.Option, command_name: str, text: str) -> bool:
    """Whether a setting's text (as compose and .env give it) means the option's default."""
    ctx = click.Context(main.get_command(click.Context(main), command_name))
    default = _default(option, command_name)
    if text == "":
        return default in (None, ())
    value = option.type_cast_value(ctx, text.split() if option.multiple else text)
    return value == default


def _services() -> dict[str, tuple[str, dict[str, str]]]:
    """compose service -> (its moddec command, {setting: the default compose gives it})."""
    out = {}
    for name, svc in _compose()["services"].items():
        command = svc["command"][0]
        given = {}
        env = svc.get("environment", {})
        for key, value in env.items():
            m = SUBST.fullmatch(str(value))
            if m:
                assert m.group(1) == key, f"{name}: {key} takes its value from {m.group(1)}"
                given[key] = m.group(2)
            else:
                given[key] = None   # a fixed value of the container (a path), no user setting
        for part in svc["command"]:
            for m in SUBST.finditer(part):
                given.setdefault(m.group(1), m.group(2))
        out[name] = (command, given)
    return out


SERVICES = _services()
ENV = _env_example()


def test_every_setting_of_env_example_is_an_option_of_some_service_with_that_default():
    used = set()
    for key, text in ENV.items():
        if key in COMPOSE_ONLY:
            continue
        readers = [(c, o[key]) for c, o in ((c, _options(c)) for c, _ in SERVICES.values()) if key in o]
        assert readers, f".env.example lists {key}, which no service's command reads"
        for command, option in readers:
            assert _same(option, command, text), \
                f".env.example: {key}={text!r}, but `moddec {command}` defaults to {_default(option, command)!r}"
        used.add(key)
    assert {"MODDEC_DEMO_KEEP", "MODDEC_HANG_TIMEOUT", "MODDEC_CHUNK_STEPS", "MODDEC_STEPS"} <= used


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_compose_gives_each_service_every_setting_it_reads_with_the_configs_default(service):
    command, given = SERVICES[service]
    options = _options(command)
    for key in ENV:
        if key in options and key not in COMPOSE_ONLY:
            assert key in given, f"compose service {service} never receives {key} (`moddec {command}` reads it)"
    for key, text in given.items():
        if text is None or key not in options:
            continue
        assert _same(options[key], command, text), \
            f"compose {service}: {key} defaults to {text!r}, `moddec {command}` to {_default(options[key], command)!r}"
        assert ENV.get(key) == text, f"compose {service}: {key} defaults to {text!r}, .env.example says {ENV.get(key)!r}"


def test_compose_image_settings_and_the_actor_replicas_agree_with_env_example():
    compose = _compose()
    text = str(compose["services"]["actor"]["deploy"]["replicas"])
    m = SUBST.fullmatch(text)
    assert m and m.group(1) == "MODDEC_ACTORS" and m.group(2) == ENV["MODDEC_ACTORS"]
    assert int(m.group(2)) == config_default("moddec.actor.watchdog:WatchdogConfig.actors")
    image = SUBST.fullmatch(compose["x-moddec"]["image"])
    assert image and ENV[image.group(1)] == image.group(2)
    base = SUBST.fullmatch(compose["services"]["router"]["build"]["args"]["BASE_IMAGE"])
    assert base and ENV[base.group(1)] == base.group(2)
    assert set(ENV) - COMPOSE_ONLY <= {k for _, g in SERVICES.values() for k in g}


def test_the_hang_timeout_is_one_number_everywhere():
    hang = config_default("moddec.actor.watchdog:WatchdogConfig.hang_timeout_s")
    assert _default(_options("watchdog")["MODDEC_HANG_TIMEOUT"], "watchdog") == hang
    train = main.get_command(click.Context(main), "train")
    option = next(p for p in train.params if p.name == "hang_timeout")
    assert option.get_default(click.Context(train)) == hang
    assert float(ENV["MODDEC_HANG_TIMEOUT"]) == hang


def test_training_options_show_the_configs_defaults_and_every_chunk_size_is_the_actors():
    from moddec.actor.service import ActorConfig
    from moddec.learner.trainer import TrainConfig

    train = main.get_command(click.Context(main), "train")
    ctx = click.Context(train)
    got = {p.name: p.get_default(ctx) for p in train.params if isinstance(p, ConfigOption)}
    cfg = TrainConfig()
    assert got["steps"] == cfg.steps and got["batch"] == cfg.batch and got["window"] == cfg.learner.gail.window
    assert got["demo_keep"] == cfg.demo_keep and got["infer_episodes"] == cfg.infer.max_episodes
    assert got["scenarios"] == cfg.scenarios and got["checkpoint_every"] == cfg.checkpoint_every
    assert got["chunk_steps"] == ActorConfig.chunk_steps
    for command in ("actor", "bench"):
        cmd = main.get_command(click.Context(main), command)
        if command == "bench":
            cmd = cmd.get_command(click.Context(cmd), "distributed")
        option = next(p for p in cmd.params if p.name == "chunk_steps")
        assert option.get_default(click.Context(cmd)) == ActorConfig.chunk_steps
    shown = train.get_help(ctx)
    assert f"default: {cfg.steps}" in shown and "MODDEC_STEPS" in shown
