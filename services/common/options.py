"""Command-line options from config dataclasses: one option per field, its default stated once.

    @dataclass(frozen=True)
    class CaptureServiceConfig:
        feature: str = ""
        '''Feature of automatic traces until a record/configure names one.'''   # the help text
        auto: bool = field(default=True, metadata=option(flag="--no-auto", help="only explicit record/stop traces"))

    add_options(parser, CaptureServiceConfig)       # --feature FEATURE, --no-auto; help shows the defaults
    config = from_args(CaptureServiceConfig, args)  # a FerlError naming a field becomes a ConfigError
                                                    # naming its flag (``--feature: ...``)

A field is ``--<prefix><name-in-kebab-case>``, typed by its annotation (``int``, ``float``, ``str``,
``Literal[...]`` gives the choices, ``tuple[X, ...]`` is comma-separated, or repeated with
``repeat=True``, ``bool`` is a switch), with its default and the first paragraph of its docstring
as help. :func:`option` refines a field (also from outside the class: ``add_options(..., meta=...)``).
Values are converted in :func:`from_args`, so a bad one is reported like any other config error.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from dataclasses import dataclass
from functools import cache
from typing import Any, Callable, Iterable, Literal, Mapping, get_args, get_origin

from ferl.errors import FerlError

KEY = "ferl.option"
"""Where :func:`option` keeps its settings in a field's metadata."""


class ConfigError(FerlError, ValueError):
    """A service option is invalid; ``field`` is its flag (or, raised by a config dataclass, the
    field's name, which :func:`from_args` turns into the flag)."""


def option(help: str | None = None, *, flag: str | None = None, metavar: str | None = None,
           choices: Iterable[Any] | None = None, repeat: bool = False, parse: Callable[[str], Any] | None = None,
           cli: bool = True) -> dict[str, Any]:
    """Field metadata: ``field(default=..., metadata=option(...))``. ``flag`` replaces the generated
    flag (a bool that defaults to True needs one, e.g. ``--fast``); ``repeat``: a tuple given once
    per item (none given: the field's default); ``parse`` turns the text of one value (of a tuple:
    one item) into the field's; ``cli=False``: not an option."""
    settings = {"help": help, "flag": flag, "metavar": metavar, "choices": None if choices is None else tuple(choices),
                "repeat": repeat, "parse": parse, "cli": cli}
    return {KEY: {k: v for k, v in settings.items() if v is not None}}


@dataclass(frozen=True)
class Option:
    """One generated option: the dataclass field, its flag, argparse dest, type and default."""

    name: str
    flag: str
    dest: str
    kind: Any
    default: Any
    settings: Mapping[str, Any]


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string right after each field), first paragraph."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, after in zip(body, body[1:]):
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr) \
                    and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
                docs[node.target.id] = " ".join(inspect.cleandoc(after.value.value).split("\n\n")[0].split())
    return docs


def _strip_optional(kind: Any) -> Any:
    if get_origin(kind) in (typing.Union, types.UnionType):
        rest = [a for a in get_args(kind) if a is not type(None)]
        return rest[0] if len(rest) == 1 else kind
    return kind


def options_of(cls: type, *, prefix: str = "", only: Iterable[str] | None = None,
               meta: Mapping[str, Mapping[str, Any]] | None = None, defaults: Any = None) -> list[Option]:
    """The options of ``cls``'s fields (those in ``only``, when given), in field order; their defaults
    are the fields' or, given ``defaults`` (an instance, e.g. a nested config's default), its values."""
    hints = typing.get_type_hints(cls)
    wanted = None if only is None else set(only)
    out = []
    for f in dataclasses.fields(cls):
        settings = {**f.metadata.get(KEY, {}), **(meta or {}).get(f.name, {}).get(KEY, {})}
        if not settings.get("cli", True) or (wanted is not None and f.name not in wanted):
            continue
        if defaults is not None:
            default = getattr(defaults, f.name)
        elif f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        flag = settings.get("flag") or f"--{prefix}{f.name}".replace("_", "-")
        out.append(Option(name=f.name, flag=flag, dest=flag.lstrip("-").replace("-", "_"),
                          kind=_strip_optional(hints[f.name]), default=default, settings=settings))
    return out


def _shown(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return "none" if value is None else '""' if value == "" else str(value)


def add_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, *, prefix: str = "",
                only: Iterable[str] | None = None, meta: Mapping[str, Mapping[str, Any]] | None = None,
                defaults: Any = None) -> None:
    """Add one option per field of ``cls`` to ``parser`` (see the module docstring)."""
    docs = field_docs(cls)
    for o in options_of(cls, prefix=prefix, only=only, meta=meta, defaults=defaults):
        s = o.settings
        text = (s.get("help") or docs.get(o.name, "")).replace("%", "%%")  # argparse formats help with %
        kw: dict[str, Any] = {"dest": o.dest}
        if o.kind is bool:
            kw["action"] = "store_false" if o.default else "store_true"
            kw["default"] = bool(o.default)
            parser.add_argument(o.flag, help=text, **kw)
            continue
        if s.get("metavar"):
            kw["metavar"] = s["metavar"]
        if get_origin(o.kind) is Literal or s.get("choices"):
            kw["choices"] = tuple(s.get("choices") or get_args(o.kind))
        if get_origin(o.kind) is tuple and s.get("repeat"):
            kw.update(action="append", default=None)
            parser.add_argument(o.flag, help=text, **kw)
            continue
        kw["default"] = o.default  # kept as is; what is typed is converted by from_args
        parser.add_argument(o.flag, help=f"{text} (default: {_shown(o.default)})".lstrip(), **kw)


_NAMES = {int: "integer", float: "number", str: "string"}


def _convert(o: Option, raw: Any) -> Any:
    """The field value of the option's raw argparse value (strings are parsed here, not by argparse)."""
    if raw is None or o.kind is bool or not isinstance(raw, (str, list)):
        return raw
    if get_origin(o.kind) is tuple:
        item = o.settings.get("parse") or get_args(o.kind)[0]
        parts = raw if isinstance(raw, list) else [p for p in raw.split(",") if p.strip()]
        try:
            return tuple(item(p) for p in parts)
        except FerlError:  # a parse that names what is wrong
            raise
        except ValueError:
            raise ConfigError(f"expected comma-separated {_NAMES.get(item, item.__name__)}s, got {raw!r}",
                              field=o.flag) from None
    if o.settings.get("parse"):
        return o.settings["parse"](raw)
    kind = get_args(o.kind)[0].__class__ if get_origin(o.kind) is Literal else o.kind
    if kind in (int, float):
        try:
            return kind(raw)
        except ValueError:
            raise ConfigError(f"expected {'an' if kind is int else 'a'} {_NAMES[kind]}, got {raw!r}",
                              field=o.flag) from None
    return kind(raw) if callable(kind) and kind is not str else raw


def from_args(cls: type, args: argparse.Namespace, *, prefix: str = "", only: Iterable[str] | None = None,
              meta: Mapping[str, Mapping[str, Any]] | None = None, defaults: Any = None, **values: Any) -> Any:
    """``cls(...)`` from the parsed options (``values`` set other fields or override). A
    :class:`FerlError` whose ``field`` is one of these fields (``name``, or ``Owner.name`` with
    ``Owner`` this class) is raised again as a :class:`ConfigError` naming the option's flag."""
    opts = options_of(cls, prefix=prefix, only=only, meta=meta, defaults=defaults)
    kw = {}
    for o in opts:
        raw = getattr(args, o.dest)
        if raw is not None or not o.settings.get("repeat"):  # a repeated option never given: the default
            kw[o.name] = _convert(o, raw)
    try:
        return cls(**{**kw, **values})
    except FerlError as exc:
        flags = {o.name: o.flag for o in opts}
        owner, _, name = (exc.field or "").rpartition(".")
        if name not in flags or owner not in ("", cls.__name__):
            raise
        raise ConfigError(exc.problem, field=flags[name]) from None
