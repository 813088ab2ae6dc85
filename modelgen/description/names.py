"""Names from a model file: every name ends up in C symbols, file names and signal labels,
so it must be a safe identifier (letters, digits and '_', starting with a letter, at most 48
characters, no C or Python keyword, none of the generator's reserved names)."""

from __future__ import annotations

import keyword
import re
from typing import Any

from csisynth.modelgen.contract.errors import ModelError

_IDENT = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,47}\Z")
# fmt: off
_C_KEYWORDS = frozenset([
    "auto", "break", "case", "char", "const", "continue", "default", "do", "double", "else", "enum", "extern",
    "float", "for", "goto", "if", "inline", "int", "long", "register", "restrict", "return", "short", "signed",
    "sizeof", "static", "struct", "switch", "typedef", "union", "unsigned", "void", "volatile", "while",
])
# fmt: on
RESERVED = frozenset({"system", "time", "casadi"})


def check_identifier(source: str, key: str, name: Any) -> str:
    """Return ``name`` if it is a safe identifier for C symbols and labels, else raise.

    Parameters
    ----------
    source : str
        The model file (or ``<python>``), for the error message.
    key : str
        Where the name is in the description, e.g. ``block[2].modes[0]``.
    name : Any
        The value to check.

    Returns
    -------
    str
        ``name``, unchanged.

    Raises
    ------
    ModelError
        If ``name`` is not a string of the identifier grammar, or is a reserved word.
    """
    if not isinstance(name, str) or not _IDENT.match(name):
        raise ModelError(
            source, key, f"expected a name of letters, digits and '_' starting with a letter (at most 48), got {name!r}"
        )
    if name in _C_KEYWORDS or keyword.iskeyword(name) or name in RESERVED:
        raise ModelError(source, key, f"{name!r} is a reserved word; choose another name")
    return name
