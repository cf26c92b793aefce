"""The command-line options of train and train_semantic, declared once: each is a config
field whose metadata (`field(..., metadata=option(...))`) holds its help, choices, metavar,
lower bound, whether a resumed run must share it, and, for a field that several flags make (a
network, an image geometry), those flags and the function that builds the value from them.
`parser` makes a tool's argparse parser from its config class and `config_from` the config
back from the parsed arguments; a flag's type, default and repetition come from the field.

A config class may give a field of its base a new default (`epochs: int = 50`): the option
declared on the base still holds. Its `HELP` class variable words the options whose meaning
depends on what the tool trains."""

from __future__ import annotations

import argparse
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, Field, dataclass, fields
from pathlib import Path
from typing import Any, TypeVar

__all__ = [
    "Flag",
    "Option",
    "config_from",
    "declared",
    "defaults",
    "exact_fields",
    "flag",
    "flag_name",
    "option",
    "parser",
]

OPTION = "pcpnet_ros.training.option"
"""The field metadata key of an Option."""

ConfigT = TypeVar("ConfigT")


@dataclass(frozen=True)
class Flag:
    """A command-line flag that is no field of its own: one of the flags a field is built
    from (`Option.flags`), with argparse's keyword arguments."""

    name: str
    arguments: Mapping[str, Any]
    group: str | None = None


def flag(name: str, group: str | None = None, **arguments: Any) -> Flag:
    """A Flag `name` (e.g. "--preset") with argparse's `arguments`, in the mutually exclusive
    `group` when named."""
    return Flag(name, arguments, group)


@dataclass(frozen=True)
class Option:
    """How a config field appears on the command line and what it promises a resumed run."""

    help: str | None = None
    choices: Sequence[str] | None = None
    metavar: str | None = None
    at_least: int | None = None
    """The least value of a count (None, where the field may be None, is always allowed)."""
    exact: bool = False
    """Whether a resumed run must share the value with its checkpoint to continue it exactly."""
    group: str | None = None
    """A mutually exclusive group of flags the field's flag belongs to."""
    flags: tuple[Flag, ...] = ()
    build: Callable[[argparse.Namespace], Any] | None = None
    """For a field made of other flags (`flags`, other fields' flags): its value from the
    parsed arguments. Such a field has no flag of its own."""


def option(
    *,
    help: str | None = None,
    choices: Sequence[str] | None = None,
    metavar: str | None = None,
    at_least: int | None = None,
    exact: bool = False,
    group: str | None = None,
    flags: tuple[Flag, ...] = (),
    build: Callable[[argparse.Namespace], Any] | None = None,
) -> dict[str, Option]:
    """A field's metadata holding its Option: `field(default=..., metadata=option(...))` (a
    field without a default is a required flag)."""
    return {OPTION: Option(help, choices, metavar, at_least, exact, group, flags, build)}


def declared(config: type[Any], name: str) -> Option | None:
    """The Option of field `name` of the dataclass `config`, declared there or on a base whose
    field it gives a new default."""
    for klass in config.__mro__:
        found: Field[Any] | None = vars(klass).get("__dataclass_fields__", {}).get(name)
        if found is not None and OPTION in found.metadata:
            spec: Option = found.metadata[OPTION]
            return spec
    return None


def _options(config: type[Any]) -> list[tuple[Field[Any], Option]]:
    """Every field of `config` that is an option, in field order, with its Option."""
    found = [(item, declared(config, item.name)) for item in fields(config)]
    return [(item, spec) for item, spec in found if spec is not None]


def flag_name(name: str) -> str:
    """The flag of field `name`: --name with dashes."""
    return "--" + name.replace("_", "-")


def exact_fields(config: type[Any]) -> tuple[str, ...]:
    """The fields a resumed run must share with its checkpoint, in field order."""
    return tuple(item.name for item, spec in _options(config) if spec.exact)


def defaults(config: type[Any]) -> dict[str, Any]:
    """Field name -> default of a config class (factories called): what its flags default to."""
    values = {}
    for item in fields(config):
        if item.default is not MISSING:
            values[item.name] = item.default
        elif item.default_factory is not MISSING:
            values[item.name] = item.default_factory()
    return values


def _repeated(hint: Any) -> bool:
    return typing.get_origin(hint) is tuple


def _kind(hint: Any) -> dict[str, Any]:
    """argparse's type or action for a field of type `hint` (X | None: as X)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        hint = next(arg for arg in typing.get_args(hint) if arg is not type(None))
    if hint is bool:
        return {"action": argparse.BooleanOptionalAction}
    if _repeated(hint):
        return {"action": "append", "type": typing.get_args(hint)[0]}
    if hint in (int, float, Path):
        return {"type": hint}
    return {}


def _arguments(config: type[Any]) -> list[Flag]:
    """Every flag of `config`'s options in field order, a field's flags where it stands."""
    hints = typing.get_type_hints(config)
    wording: Mapping[str, str] = getattr(config, "HELP", {})
    default = defaults(config)
    made: list[Flag] = []
    for item, spec in _options(config):
        made += spec.flags
        if spec.build is not None:
            continue
        hint = hints[item.name]
        arguments = _kind(hint)
        if item.name in default:
            arguments["default"] = [] if _repeated(hint) else default[item.name]
        else:
            arguments["required"] = True
        for name in ("choices", "metavar"):
            if getattr(spec, name) is not None:
                arguments[name] = getattr(spec, name)
        arguments["help"] = wording.get(item.name, spec.help)
        made.append(Flag(flag_name(item.name), {"dest": item.name, **arguments}, spec.group))
    return made


def parser(config: type[Any], prog: str, description: str) -> argparse.ArgumentParser:
    """The argparse parser of a tool whose runs are `config`s: one flag per option field (its
    flags for a field built from others), defaults the config's; the flags of a mutually
    exclusive group stand together, where its first one would."""
    made = argparse.ArgumentParser(prog=prog, description=description)
    flags = _arguments(config)
    for number, first in enumerate(flags):
        if first.group is None:
            made.add_argument(first.name, **first.arguments)
        elif first.group not in (f.group for f in flags[:number]):
            group = made.add_mutually_exclusive_group()
            for member in flags[number:]:
                if member.group == first.group:
                    group.add_argument(member.name, **member.arguments)
    return made


def config_from(config: type[ConfigT], args: argparse.Namespace) -> ConfigT:
    """The `config` of parsed arguments (of `parser(config, ...)`), checked as it is built."""
    hints = typing.get_type_hints(config)
    values: dict[str, Any] = {}
    for item, spec in _options(config):
        if spec.build is not None:
            values[item.name] = spec.build(args)
        elif _repeated(hints[item.name]):
            values[item.name] = tuple(getattr(args, item.name))
        else:
            values[item.name] = getattr(args, item.name)
    return config(**values)
