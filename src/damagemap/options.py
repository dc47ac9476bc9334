"""Command options generated from settings fields: one source for a flag's type, help and default.

An option that sets a setting is a :class:`SettingOption` naming it as ``section.key``: a
section of :class:`damagemap.config.Settings` (``georeference.gps_sigma_horizontal_m``), or
of a command that is not a stage (:data:`damagemap.config.COMMAND_SETTINGS`:
``train.epochs``, ``simulate.agl_m``). Its click type (a Literal's choices), its help (the
field's ``#:`` documentation in config.py) and the default its help shows are read from the
field, so none of them is written twice.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from collections.abc import Callable
from typing import Any, Literal

import click

from damagemap.config import COMMAND_SETTINGS, Settings, field_docs


def default_section(section: str) -> Any:
    """A settings section (or a command's settings) holding its defaults."""
    if section in COMMAND_SETTINGS:
        return COMMAND_SETTINGS[section]()
    return getattr(Settings(), section)


def setting_default(dotted: str) -> Any:
    """The default of a setting (``section.key``), read from the settings dataclasses."""
    section, _, key = dotted.partition(".")
    return getattr(default_section(section), key)


def shown_default(value: Any) -> str:
    """A setting's default as --help shows it (4.0 -> 4, None -> none, [a, b] -> a, b)."""
    if value is None:
        return "none"
    if isinstance(value, list | tuple):
        return ", ".join(shown_default(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def with_default(text: str, dotted: str) -> str:
    """Help text that ends with the setting's name and its default, generated from config.py."""
    return f"{text} [setting {dotted}, default: {shown_default(setting_default(dotted))}]"


def _setting_field(dotted: str) -> tuple[type, str]:
    section, _, key = dotted.partition(".")
    cls = type(default_section(section))
    if key not in {f.name for f in dataclasses.fields(cls)}:
        raise KeyError(f"no setting {dotted}")
    return cls, key


def setting_help(dotted: str) -> str:
    """The first sentence of a setting's documentation (its ``#:`` comment in config.py)."""
    cls, key = _setting_field(dotted)
    doc = field_docs(cls).get(key, "").replace("``", "")
    # A sentence ends at ". " before a capital letter, a digit, a quote or a bracket, not at
    # "e.g. ".
    first = re.split(r"(?<!e\.g)(?<!i\.e)\.\s+(?=[A-Z0-9\"(])", doc, maxsplit=1)[0]
    return first if first.endswith(".") else f"{first}."


def _setting_type(dotted: str) -> Any:
    """The click type of a setting: its field's type without None; a Literal is a choice."""
    cls, key = _setting_field(dotted)
    hint = typing.get_type_hints(cls)[key]
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if typing.get_origin(hint) is list:
        hint = typing.get_args(hint)[0]
    if typing.get_origin(hint) is Literal:
        return click.Choice([str(a) for a in typing.get_args(hint)])
    return hint


class SettingOption(click.Option):
    """A command option that sets one setting (``section.key``): its type (a Literal's
    choices), its help (the field's documentation, unless ``help`` is given) and the default
    its help shows all come from the field in config.py. Not given, it leaves the setting to
    ``--config`` / ``--set`` or the field's default (click's own default stays None; a flag
    not given sets nothing either); ``to_setting`` converts a value."""

    def __init__(
        self,
        param_decls: list[str],
        *,
        setting: str,
        help: str | None = None,
        to_setting: Callable[[Any], Any] | None = None,
        **attrs: Any,
    ) -> None:
        self.setting = setting
        self.to_setting = to_setting
        if not attrs.get("is_flag"):
            attrs.setdefault("type", _setting_type(setting))
        text = with_default(help or setting_help(setting), setting)
        super().__init__(param_decls, help=text, **attrs)


def setting_option(
    *param_decls: str, setting: str, **attrs: Any
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """``@setting_option("--gps-sigma", setting="georeference.gps_sigma_horizontal_m")``."""
    return click.option(*param_decls, cls=SettingOption, setting=setting, **attrs)


def setting_flags(ctx: click.Context) -> dict[str, Any]:
    """``{setting: value}`` of the command's setting options the user gave (None: not given)."""
    flags: dict[str, Any] = {}
    for param in ctx.command.params:
        if isinstance(param, SettingOption) and param.name is not None:
            value = ctx.params.get(param.name)
            if value is None or value == () or (param.is_flag and value is False):
                continue
            flags[param.setting] = param.to_setting(value) if param.to_setting else value
    return flags


def command_settings(ctx: click.Context, section: str, **values: Any) -> Any:
    """The settings of a command that is not a stage (:data:`COMMAND_SETTINGS`): the fields'
    defaults, then the command's setting options the user gave, then ``values``."""
    prefix = f"{section}."
    given = {k[len(prefix) :]: v for k, v in setting_flags(ctx).items() if k.startswith(prefix)}
    return COMMAND_SETTINGS[section](**{**given, **values})
