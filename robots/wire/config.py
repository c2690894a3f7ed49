"""One configuration mechanism for every fleet process: a settings class is the only place a
process's knobs are written down, and its command line and environment both come from it.

A process describes its configuration once, as a pydantic-settings class (normally derived
from :class:`FleetSettings`): each field's name, annotation, default and ``description``.
:func:`add_options` derives the command-line options from that class and :func:`load` builds
the settings from the parsed command line over the environment over the defaults:

- field ``api_port`` is the option ``--api-port`` and the variable ``VOA_API_PORT`` (the
  class's ``env_prefix`` followed by the name in capitals; ``VOA_`` unless a class says
  otherwise, e.g. ``voa drone-sim``'s ``VOA_DRONE_``);
- a list (``list[T]``, ``tuple[T, ...]``) is comma-separated in its variable, and its option
  may be repeated, each occurrence comma-separated too; given at all on the command line, the
  occurrences together replace the variable.  A fixed-length tuple (a point such as
  ``LAT,LON,ALT``) is one comma-separated value;
- an empty variable counts as unset;
- the command line and the environment both hand pydantic strings, so one set of validation
  rules holds for both, and a refusal names where the value came from:
  ``VOA_API_PORT='many': Input should be a valid integer, ...`` or ``--api-port 'many': ...``;
- a ``bool`` is a switch, ``--public-read`` / ``--no-public-read``, its variable ``true`` /
  ``false`` (or ``1`` / ``0``, ``yes`` / ``no``);
- ``--help`` shows each field's description, variable and default.

This module sits in ``robots.wire``, the lowest layer every process (robots, drone,
coordinator) may import; it imports nothing of the fleet itself.
"""

from __future__ import annotations

import argparse
import os
import types
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

from pydantic import ValidationError, model_validator
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, SettingsConfigDict, SettingsError

S = TypeVar("S", bound=BaseSettings)

#: What a field's annotation makes of its option: one value, a list, a fixed-length point, or
#: a switch (a ``bool``: ``--public-read`` / ``--no-public-read``).
Shape = Literal["scalar", "list", "point", "switch"]


class ConfigError(ValueError):
    """A setting that cannot be used; the message is one line naming its source."""


@dataclass(frozen=True)
class Metavar:
    """The placeholder ``--help`` shows for a field's value (``Annotated[str, Metavar("URL")]``);
    without one it is the field's name in capitals, or its choices."""

    text: str


def split_commas(value: str) -> list[str]:
    """``"a, b,,c"`` → ``["a", "b", "c"]``: the one way lists are written, on the command line
    and in the environment."""
    return [part.strip() for part in value.split(",") if part.strip()]


class FleetSettings(BaseSettings):
    """Base of every process's settings: variables ``VOA_<FIELD>``, empty ones unset, lists and
    points comma-separated (pydantic-settings would read them as JSON otherwise)."""

    model_config = SettingsConfigDict(
        env_prefix="VOA_", env_ignore_empty=True, enable_decoding=False, extra="ignore"
    )

    @model_validator(mode="before")
    @classmethod
    def _split_lists(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        fields = cls.model_fields
        return {
            name: split_commas(value)
            if isinstance(value, str)
            and name in fields
            and _shape(fields[name])[0] in ("list", "point")
            else value
            for name, value in data.items()
        }


def env_name(cls: type[BaseSettings], name: str) -> str:
    """The environment variable of field ``name``, e.g. ``VOA_API_PORT``."""
    return f"{cls.model_config.get('env_prefix', '')}{name}".upper()


def env_names(cls: type[BaseSettings]) -> dict[str, str]:
    """Field name → environment variable, for every field of ``cls``."""
    return {name: env_name(cls, name) for name in cls.model_fields}


def flag(name: str) -> str:
    """The option of field ``name``: ``api_port`` → ``--api-port``."""
    return "--" + name.replace("_", "-")


def add_options(
    parser: Any,
    cls: type[BaseSettings],
    *,
    only: Collection[str] | None = None,
    skip: Collection[str] = (),
) -> None:
    """Add one option per field of ``cls`` to ``parser`` (an ``ArgumentParser`` or one of its
    groups): ``only`` those fields if given, never those in ``skip``.  Each option stores the
    string(s) given, or ``None`` when absent; :func:`load` validates them."""
    for name, field in cls.model_fields.items():
        if (only is not None and name not in only) or name in skip:
            continue
        shape, choices = _shape(field)
        metavar = next((m.text for m in field.metadata if isinstance(m, Metavar)), None)
        if metavar is None and choices:
            metavar = "{" + ",".join(choices) + "}"
        kwargs: dict[str, Any] = {"dest": name, "default": None, "help": _help(cls, name, shape)}
        if metavar is not None:
            kwargs["metavar"] = metavar
        if shape == "list":
            kwargs.update(action="extend", type=split_commas)
        elif shape == "point":
            kwargs["type"] = split_commas
        elif shape == "switch":
            kwargs.pop("metavar", None)
            kwargs["action"] = argparse.BooleanOptionalAction
        parser.add_argument(flag(name), **kwargs)


def given_options(cls: type[BaseSettings], args: argparse.Namespace) -> dict[str, Any]:
    """The fields of ``cls`` given on the command line ``args`` was parsed from."""
    return {
        name: getattr(args, name)
        for name in cls.model_fields
        if getattr(args, name, None) is not None
    }


def load(cls: type[S], args: argparse.Namespace, *, ignore_env: Collection[str] = ()) -> S:
    """``cls`` from the options in ``args`` over the environment over the defaults.

    Fields in ``ignore_env`` take their default unless given on the command line, whatever the
    environment says (a command-line choice between alternatives shadows the variables of
    all of them).  Raises :class:`ConfigError` with a one-line reason."""
    given = given_options(cls, args)
    values = {
        name: cls.model_fields[name].get_default(call_default_factory=True)
        for name in ignore_env
        if name not in given
    } | given
    try:
        return cls(**values)
    except ValidationError as exc:
        raise ConfigError(_describe(cls, exc, given)) from None
    except SettingsError as exc:  # a class that decodes its variables (JSON) met a bad one
        raise ConfigError(str(exc)) from None


def _describe(cls: type[BaseSettings], exc: ValidationError, given: Mapping[str, Any]) -> str:
    """Every error of ``exc`` on one line, each with the option or variable it came from."""
    parts: list[str] = []
    for error in exc.errors():
        message = error["msg"].removeprefix("Value error, ")
        loc = error["loc"]
        name = loc[0] if loc else None
        if isinstance(name, str) and name in cls.model_fields:
            field = cls.model_fields[name]
            if _shape(field)[0] == "point" and error["type"] in ("missing", "too_long"):
                length = len(get_args(_without_none(field.annotation)))
                message = f"wants {length} comma-separated values"
            elif len(loc) > 1 and isinstance(loc[1], int):  # one item of a list or point
                message = f"item {loc[1] + 1}: {message}"
            message = f"{_source(cls, name, given)}: {message}"
        parts.append(message)
    return "; ".join(dict.fromkeys(parts))


def _source(cls: type[BaseSettings], name: str, given: Mapping[str, Any]) -> str:
    if name in given:
        value = given[name]
        text = ",".join(value) if isinstance(value, list) else str(value)
        return f"{flag(name)} {text!r}"
    var = env_name(cls, name)
    # pydantic-settings matches variable names without regard to case, so this does too.
    raw = next((v for k, v in os.environ.items() if k.upper() == var), None)
    return f"{var}={raw!r}" if raw is not None else f"{flag(name)} / {var}"


def _shape(field: FieldInfo) -> tuple[Shape, tuple[str, ...]]:
    """How ``field`` is written on the command line, and its choices if it has a fixed set."""
    annotation = _without_none(field.annotation)
    origin, params = get_origin(annotation), get_args(annotation)
    if origin is list or (origin is tuple and len(params) == 2 and params[1] is Ellipsis):
        return "list", _choices(_without_none(params[0]))
    if origin is tuple:
        return "point", ()
    if annotation is bool:
        return "switch", ()
    if annotation in (str, int, float) or origin is Literal:
        return "scalar", _choices(annotation)
    raise TypeError(f"no command-line form for a setting of type {annotation!r}")


def _without_none(annotation: Any) -> Any:
    """``X | None`` → ``X`` (an absent option or variable is how a setting stays ``None``)."""
    if get_origin(annotation) in (Union, types.UnionType):
        rest = [a for a in get_args(annotation) if a is not type(None)]
        if len(rest) == 1:
            return rest[0]
    return annotation


def _choices(annotation: Any) -> tuple[str, ...]:
    return tuple(str(c) for c in get_args(annotation)) if get_origin(annotation) is Literal else ()


def _help(cls: type[BaseSettings], name: str, shape: Shape) -> str:
    field = cls.model_fields[name]
    where = [f"env {env_name(cls, name)}"]
    default = field.get_default(call_default_factory=True)
    where.append("default: not set" if default is None else f"default {_text(default)}")
    if shape == "list":
        where.insert(0, "comma-separated or repeated")
    text = f"{field.description or name.replace('_', ' ')} ({'; '.join(where)})"
    return text.replace("%", "%%")  # argparse formats help with %


def _text(value: Any) -> str:
    if isinstance(value, Sequence) and not isinstance(value, str):
        return ",".join(_text(v) for v in value) if value else "none"
    if isinstance(value, float):
        short = f"{value:g}"  # 1200 rather than 1200.0, unless that loses digits
        return short if float(short) == value else repr(value)
    return str(value)
