"""Command-line options generated from a config dataclass, so a stage's settings are written once.

Each plain field (int, float, str, bool, optional or a tuple of str) becomes `--field-name` with the
field's default, its type, and the comment written beside (or just above) the field as its help. A
bool is `on`/`off`; a tuple of str is a repeatable option named in the singular (`ablations` ->
`--ablation`), and so is a dict of loss weights, one `NAME=VALUE` at a time over its defaults
(`weights` -> `--weight occupancy=1`). Fields of other types (Adam betas) stay settings of the code.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import types
import typing

_FIELD = re.compile(r"^\s+(\w+)\s*:")


def field_comments(cls) -> dict[str, str]:
    """{field: its comment}: the text after `#` on the field's line, else the comment lines just above it."""
    comments, above = {}, []
    for line in inspect.getsource(cls).splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            above.append(stripped[1:].strip())
            continue
        match = _FIELD.match(line)
        if match:
            code, _, trailing = line.partition("  # ")
            text = trailing.strip() if trailing else " ".join(above)
            if text:
                comments[match.group(1)] = text
        above = []
    return comments


def _kind(hint) -> tuple[type | None, bool]:
    """(value type, repeatable) of a field's type hint; (None, False) for types that are not options."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1:
        hint = args[0]
    if hint in (int, float, str, bool):
        return hint, False
    if typing.get_origin(hint) is tuple and typing.get_args(hint) == (str, ...):
        return str, True
    if hint is dict or typing.get_origin(hint) is dict:
        return dict, True
    return None, False


def _weight(names: list[str]):
    """The type of a `NAME=VALUE` option whose names are `names`."""

    def parse(text: str) -> tuple[str, float]:
        name, sep, value = text.partition("=")
        if not sep or name not in names:
            raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(names)}, got {text!r}")
        try:
            number = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: {value!r} is not a number") from None
        if not number >= 0 or number == float("inf"):
            raise argparse.ArgumentTypeError(f"{name}: a weight is a finite number >= 0, got {value}")
        return name, number

    return parse


def _on_off(text: str) -> bool:
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")
    return text == "on"


def add_config_options(
    parser: argparse.ArgumentParser, cls, skip: tuple[str, ...] = (), choices: dict | None = None
) -> None:
    """Add an option for each plain field of the dataclass `cls` (not those in `skip`); `choices`:
    {field: accepted values}. Options are stored under the field's name."""
    hints = typing.get_type_hints(cls)
    comments = field_comments(cls)
    for f in dataclasses.fields(cls):
        kind, repeatable = _kind(hints[f.name])
        if kind is None or f.name in skip:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        help_text = comments.get(f.name, "")
        accepted = (choices or {}).get(f.name)
        if kind is dict:
            shown = ", ".join(f"{k}={v:g}" for k, v in default.items())
            parser.add_argument(
                "--" + f.name.removesuffix("s").replace("_", "-"),
                dest=f.name,
                action="append",
                default=[],
                type=_weight(list(default)),
                metavar="NAME=VALUE",
                help=f"{help_text} (repeatable; default {shown})",
            )
        elif repeatable:
            flag = "--" + f.name.removesuffix("s").replace("_", "-")
            parser.add_argument(
                flag,
                dest=f.name,
                action="append",
                default=list(default),
                choices=accepted,
                metavar="NAME",
                help=help_text,
            )
        elif kind is bool:
            parser.add_argument(
                "--" + f.name.replace("_", "-"),
                dest=f.name,
                type=_on_off,
                default=default,
                metavar="{on,off}",
                help=f"{help_text} (default {'on' if default else 'off'})",
            )
        else:
            shown = "" if default is None else f" (default {default})"
            parser.add_argument(
                "--" + f.name.replace("_", "-"),
                dest=f.name,
                type=kind,
                default=default,
                choices=accepted,
                help=help_text + shown,
            )


def config_from_args(cls, args: argparse.Namespace, **values):
    """An instance of `cls` from the options `add_config_options` added (and `values` for the rest)."""
    names = {f.name for f in dataclasses.fields(cls)}
    given = {name: getattr(args, name) for name in names if hasattr(args, name)}
    defaults = {
        f.name: f.default_factory() for f in dataclasses.fields(cls) if f.default_factory is not dataclasses.MISSING
    }
    for name, hint in typing.get_type_hints(cls).items():
        kind, repeatable = _kind(hint)
        if name in given and kind is dict:
            given[name] = {**defaults[name], **dict(given[name])}
        elif name in given and repeatable:
            given[name] = tuple(given[name])
    return cls(**{**given, **values})
