"""What every study shares: its command line, built from the study's arguments dataclass.

A study declares its arguments as a frozen dataclass whose fields carry their help text in
``metadata["help"]`` (see :func:`arg`); :func:`parse_args` turns every field into a flag
(``trials`` -> ``--trials``; booleans are switches) with that help and the default shown.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, TypeVar

from multicas.transport.process import OneLineParser

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

ArgsT = TypeVar("ArgsT", bound="DataclassInstance")


def arg(default: Any, help: str) -> Any:
    """A dataclass field with a default and the help line of its flag."""
    return dataclasses.field(default=default, metadata={"help": help})


def parse_args(cls: type[ArgsT], argv: Sequence[str], *, prog: str, description: str) -> ArgsT:
    """Parse ``argv`` into ``cls`` (a dataclass of study arguments); usage errors are one line, exit 2."""
    parser = OneLineParser(prog=prog, description=description)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        help_text = f.metadata.get("help", "")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action="store_true", help=help_text)
        else:
            kind = int if f.type in ("int", int) else float if f.type in ("float", float) else str
            parser.add_argument(flag, type=kind, default=f.default, help=f"{help_text} (default %(default)s)")
    return cls(**vars(parser.parse_args(list(argv))))
