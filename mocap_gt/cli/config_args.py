"""Command-line options built from the frozen config dataclasses (``DetectorConfig``, ...).

Each config field is documented once, by the one-line comment beside it in the dataclass; the
CLI reads those comments for ``--help`` and sets fields with repeated ``--<group> NAME=VALUE``
options, typed by the field's default (bool: true/false, int, float, str; ``none`` for fields
whose default may be None).
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import io
import tokenize
from functools import lru_cache


@lru_cache(maxsize=None)
def field_docs(cls) -> dict[str, str]:
    """{field name: the comment on its line} of a dataclass, read from its source."""
    docs: dict[str, str] = {}
    names = {f.name for f in dataclasses.fields(cls)}
    src = inspect.getsource(cls)
    pending = None
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.NAME and tok.start[1] == 4 and tok.string in names:
            pending = tok.string
        elif tok.type == tokenize.COMMENT and pending:
            docs[pending] = tok.string.lstrip("# ").strip()
            pending = None
        elif tok.type == tokenize.NEWLINE:
            pending = None
    return docs


def config_help(cls, hide=()) -> str:
    """Lines 'name=default  doc' of every field of ``cls`` but those in ``hide``."""
    docs = field_docs(cls)
    rows = []
    for f in dataclasses.fields(cls):
        if f.name in hide:
            continue
        d = f.default
        shown = f"{d:.6g}" if isinstance(d, float) else str(d).lower() if isinstance(d, bool) else str(d)
        rows.append(f"  {f.name}={shown}".ljust(34) + " " + docs.get(f.name, ""))
    return "\n".join(rows)


def _convert(cls, name: str, text: str):
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    d = f.default
    t = text.strip()
    if t.lower() == "none" and "None" in str(f.type):
        return None
    try:
        if isinstance(d, bool):
            if t.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return t.lower() in ("true", "1", "yes")
        if isinstance(d, int):
            return int(t)
        if isinstance(d, float) or d is None:
            v = float(t)
            if v != v or v in (float("inf"), float("-inf")):
                raise ValueError
            return v
        return t
    except ValueError:
        kind = "true/false" if isinstance(d, bool) else type(d).__name__ if d is not None else "number"
        raise argparse.ArgumentTypeError(f"{name}: expected {kind}, got {text!r}") from None


def parse_config(cls, items: list[str] | None, reserved: dict | None = None):
    """``cls`` with the fields given as 'NAME=VALUE' strings replaced; ArgumentTypeError for an
    unknown name, a value of the wrong type or a ``reserved`` name ({name: the option that sets
    it}); ValueError from the dataclass's own checks."""
    reserved = reserved or {}
    names = {f.name for f in dataclasses.fields(cls)} - set(reserved)
    changes = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        name = name.strip().replace("-", "_")
        if name in reserved:
            raise argparse.ArgumentTypeError(f"{name} is set by {reserved[name]} (which would override it)")
        if not sep or name not in names:
            raise argparse.ArgumentTypeError(
                f"{item!r}: expected NAME=VALUE with NAME one of {', '.join(sorted(names))}")
        changes[name] = _convert(cls, name, value)
    return cls(**changes)


def add_config_option(parser, flag: str, cls, what: str) -> None:
    """Add a repeatable ``flag NAME=VALUE`` option for the fields of ``cls`` (dest = flag name)."""
    parser.add_argument(flag, action="append", metavar="NAME=VALUE", default=None,
                        help=f"set a {what} setting (repeatable); see the list below")
