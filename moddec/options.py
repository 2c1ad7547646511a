"""Command-line options whose defaults come from the typed configs they fill, so that a default is
written once, in its config's field.

``config_option("--steps", "moddec.learner.trainer:TrainConfig.steps", help=...)`` is an option
whose default (shown in ``--help``) is ``TrainConfig().steps``; a dotted path reaches into nested
configs (``TrainConfig.learner.gail.window``) and a module constant works as well
(``moddec.common.wire.keys:DEFAULT_RUN``). The help text is the option's, or else the field's
``metadata["help"]``. The config is imported when a default is first needed (parsing or help of
that very command), never at import: the configs' modules pull in torch, and ``moddec --help``
stays fast.
"""

from __future__ import annotations

import dataclasses
import importlib
from functools import lru_cache

import click


@lru_cache(maxsize=None)
def _default_instance(cls):
    return cls()


def resolve(source: str):
    """(the default value, the field's help or None) of ``module:Name.path``."""
    module, _, path = source.partition(":")
    obj, help_text = importlib.import_module(module), None
    for name in path.split("."):
        if isinstance(obj, type) and dataclasses.is_dataclass(obj):
            obj = _default_instance(obj)     # default_factory fields exist only on instances
        if dataclasses.is_dataclass(obj):
            meta = {f.name: f.metadata for f in dataclasses.fields(obj)}.get(name, {})
            help_text = meta.get("help")
        obj = getattr(obj, name)
    return obj, help_text


def config_default(source: str):
    return resolve(source)[0]


class ConfigOption(click.Option):
    """A click option whose default and help come from a config field (see the module docstring)."""

    def __init__(self, *decls, source: str, **kw) -> None:
        self.source, self._resolved = source, False
        self._explicit_type = "type" in kw
        kw.setdefault("show_default", True)
        kw.setdefault("show_envvar", "envvar" in kw)
        super().__init__(*decls, **kw)

    def _resolve(self) -> None:
        if self._resolved:
            return
        self._resolved = True
        value, help_text = resolve(self.source)
        if self.multiple and value is not None:
            value = tuple(value)
        self.default = value
        if not self.help and help_text:
            self.help = help_text
        if not self._explicit_type and not self.is_flag and value is not None:
            sample = value[0] if self.multiple and value else value
            if not (self.multiple and not value):
                self.type = click.types.convert_type(None, sample)

    def get_default(self, ctx, call=True):
        self._resolve()
        return super().get_default(ctx, call)

    def get_help_record(self, ctx):
        self._resolve()
        return super().get_help_record(ctx)

    def process_value(self, ctx, value):
        self._resolve()
        return super().process_value(ctx, value)


def config_option(*decls, source: str, **kw):
    """``click.option`` with ``ConfigOption``."""
    return click.option(*decls, cls=ConfigOption, source=source, **kw)
