"""cli/sections.py — --help in sections for the stage scripts, with their flags kept flat (tyro).

A script's Args stays one flat dataclass (what code and tests construct); `sectioned(Args, ...)` builds the
dataclass tyro parses: one nested dataclass per section (a --help group, no flag prefix), each field with its
docstring as help, the given metavar, and for a flag whose unset value is a sentinel (None) a line saying what
happens then instead of "(default: None)". `flatten` turns the parsed sections back into the flat fields.
Two shapes tyro has no spelling for: a `bool | None` field shown as a pair of flags, --x and --no-x (tyro would
render "--x {None,True,False}"; `flag_pair` reads the pair back), and a command-line-only flag that is no field
(e.g. CleanRL's --track, which the script turns into a field's value).
"""

from __future__ import annotations

import ast
import inspect
import math
import typing
from dataclasses import MISSING, field, fields, is_dataclass, make_dataclass
from typing import Annotated

import tyro


def field_docstrings(cls) -> dict[str, str]:
    """The docstring under each field of a dataclass (what tyro shows as help), read from its source."""
    body = ast.parse(inspect.getsource(cls)).body[0].body
    return {a.target.id: " ".join(b.value.value.split()) for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)}


def optional_metavar(hint) -> str | None:
    """STR for `str | None` (INT, FLOAT likewise): what tyro would show as {None}|STR, the None being the default."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if type(None) in typing.get_args(hint) and len(args) == 1:
        return {str: "STR", int: "INT", float: "FLOAT"}.get(args[0])
    return None


def with_flat_help(cls) -> type:
    """A nested dataclass (a job's resources) rebuilt so that tyro shows it as the sections: each field's docstring
    on flowing lines, `X | None` as X. `flatten` turns a parsed value back into cls."""
    hints, docs = typing.get_type_hints(cls, include_extras=True), field_docstrings(cls)
    parts = []
    for f in fields(cls):
        marker = tyro.conf.arg(help=docs.get(f.name, ""), metavar=optional_metavar(hints[f.name]))
        default = field(default=f.default) if f.default is not MISSING else field(default_factory=f.default_factory)
        parts.append((f.name, Annotated[hints[f.name], marker], default))
    rebuilt = make_dataclass(cls.__name__, parts)
    rebuilt.__doc__, rebuilt.flat_of = cls.__doc__, cls
    return rebuilt


def sectioned(cls, sections: dict[str, tuple[str, str]], unset: dict[str, str] | None = None,
              metavars: dict[str, str] | None = None, required: tuple[str, ...] = (),
              flag_pairs: dict[str, str] | None = None, extra_flags: dict[str, tuple[str, str]] | None = None
              ) -> type:
    """`sections` maps the first field of each section to (group name, title); `unset` a field to what its unset
    value does; `required` fields are shown (and parsed) as required, without a default; `flag_pairs` a
    `bool | None` field to the help of its --no- flag (the two flags' values come back as `name` and `no_name`);
    `extra_flags` a bool flag that is no field of cls to (the field it is shown before, its help)."""
    unset, metavars, flag_pairs, extra_flags = unset or {}, metavars or {}, flag_pairs or {}, extra_flags or {}
    hints, docs = typing.get_type_hints(cls, include_extras=True), field_docstrings(cls)
    extra_before = {before: (name, text) for name, (before, text) in extra_flags.items()}
    groups: dict[str, tuple[str, list]] = {}
    nested = []  # a dataclass field (e.g. a job's resources) keeps its own group and its --field.subfield flags
    for f in fields(cls):
        if f.name in sections:
            groups[sections[f.name][0]] = (sections[f.name][1], [])
        if is_dataclass(hints[f.name]):
            rebuilt = with_flat_help(hints[f.name])
            nested.append((f.name, Annotated[rebuilt, tyro.conf.arg(help=docs.get(f.name, ""))],
                           field(default_factory=lambda make=f.default_factory, rebuilt=rebuilt:
                                 rebuilt(**{g.name: getattr(make(), g.name) for g in fields(rebuilt)}))))
            continue
        section_fields = list(groups.values())[-1][1]
        if f.name in extra_before:
            name, text = extra_before[f.name]
            section_fields.append((name, Annotated[bool, tyro.conf.arg(help=text)], field(default=False)))
        hint = f"(default: {unset[f.name]})" if f.name in unset else None
        marker = tyro.conf.arg(help=docs.get(f.name, ""), metavar=metavars.get(f.name, optional_metavar(hints[f.name])),
                               help_behavior_hint=hint)
        if f.name in flag_pairs:  # two flags of one field, each False unless given
            no_marker = tyro.conf.arg(help=flag_pairs[f.name], help_behavior_hint="")
            section_fields.extend([
                (f.name, Annotated[bool, tyro.conf.FlagCreatePairsOff, marker], field(default=False)),
                (f"no_{f.name}", Annotated[bool, tyro.conf.FlagCreatePairsOff, no_marker], field(default=False))])
            continue
        if f.name in required:  # required: the type without its None, and no default
            kind = next(t for t in typing.get_args(hints[f.name]) if t is not type(None))
            section_fields.append((f.name, Annotated[kind, marker]))
            continue
        default = field(default=f.default) if f.default is not MISSING else field(default_factory=f.default_factory)
        section_fields.append((f.name, Annotated[hints[f.name], marker], default))
    parts = []
    for name, (title, section_fields) in groups.items():
        section_fields.sort(key=lambda x: len(x) == 3)  # fields without a default first (dataclass rule)
        section = make_dataclass(name, section_fields)
        section.__doc__ = title
        kind = Annotated[section, tyro.conf.OmitArgPrefixes]
        has_required = any(len(x) == 2 for x in section_fields)
        parts.append((name, kind) if has_required else (name, kind, field(default_factory=section)))
    parts.sort(key=lambda x: len(x) == 3)
    return make_dataclass(cls.__module__, parts + nested)


def flatten(parsed) -> dict:
    """The flat field values of a parsed `sectioned` dataclass (a nested dataclass field stays one value)."""
    flat = {}
    for f in fields(parsed):
        value = getattr(parsed, f.name)
        if type(value).__name__ == f.name and is_dataclass(value):  # a section: its fields, flat
            flat.update({g.name: getattr(value, g.name) for g in fields(value)})
        elif hasattr(type(value), "flat_of"):  # a nested dataclass, as with_flat_help rebuilt it
            flat[f.name] = type(value).flat_of(**{g.name: getattr(value, g.name) for g in fields(value)})
        else:
            flat[f.name] = value
    return flat


def flag_pair(flat: dict, name: str, both_given: str) -> bool | None:
    """A `flag_pairs` field's value from flatten's dict, whose --no- flag it removes: True for --x, False for
    --no-x, None for neither; SystemExit(both_given) for both."""
    yes, no = flat[name], flat.pop(f"no_{name}")
    if yes and no:
        raise SystemExit(both_given)
    return True if yes else False if no else None


def check_numbers(args, ranges: dict[str, tuple]) -> None:
    """Every numeric flag of `ranges` (field -> (lowest, highest or None, whether the lowest is allowed)) in its
    range, or a one-line SystemExit naming the flag (called before anything is written; issue 43.5)."""
    for name, (low, high, low_allowed) in ranges.items():
        value = getattr(args, name)
        if value is None:  # an optional flag left unset
            continue
        if not math.isfinite(value) or (value < low if low_allowed else value <= low) or (high is not None
                                                                                            and value > high):
            wanted = (f"{'>=' if low_allowed else '>'} {low}" if high is None else
                      f"in {'[' if low_allowed else '('}{low}, {high}]")
            raise SystemExit(f"error: --{name.replace('_', '-')} {value}: expected a number {wanted}")
