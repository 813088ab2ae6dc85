"""Signal labels: ``name`` or ``name[index]``, with ``name`` dot-separated identifiers.

The one grammar of labels in the model, the manifest, result files and the command line
(``bus.rate``, ``bus.rate[2]``, ``im.damping[3]``). A label that carries an index names one
scalar of a vector signal; some parameters carry their index in their own label (one
parameter each), which tables match as they are before splitting the index off.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from csisynth.modelgen.contract.errors import PlantError

__all__ = ["Label", "LabelError"]

_NAME = r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*"
_NAME_RE = re.compile(_NAME)
_LABEL_RE = re.compile(rf"(?P<name>{_NAME})(?:\[(?P<index>\d+)\])?")


class LabelError(PlantError):
    """Text that is not a label of the grammar ``name`` or ``name[index]``."""


@dataclass(frozen=True)
class Label:
    """A parsed label: the name of a signal and, for one scalar of it, the index.

    Parameters
    ----------
    name : str
        Dot-separated identifiers (``[A-Za-z_][A-Za-z0-9_]*``), e.g. ``bus.rate``.
    index : int or None
        Zero-based component of a vector signal, or None for the whole signal.
    """

    name: str
    index: int | None = None

    def __post_init__(self):
        Label.check_name(self.name)
        if self.index is not None and (
            isinstance(self.index, bool) or not isinstance(self.index, int) or self.index < 0
        ):
            raise LabelError(f"invalid index {self.index!r} of label {self.name!r}: a whole number >= 0")

    @classmethod
    def parse(cls, text: str, what: str = "signal") -> Label:
        """The label written as ``text``.

        Parameters
        ----------
        text : str
            ``name`` or ``name[index]``.
        what : str
            What the label names, for the error message ("signal", "parameter", ...).

        Returns
        -------
        Label

        Raises
        ------
        LabelError
            ``text`` is not of the grammar (one line naming it).
        """
        m = _LABEL_RE.fullmatch(text) if isinstance(text, str) else None
        if not m:
            raise LabelError(f"invalid {what} label {text!r}: {_EXPECTED}")
        return cls(m["name"], None if m["index"] is None else int(m["index"]))

    @staticmethod
    def check_name(text: str, what: str = "signal") -> str:
        """``text`` if it is a label name without index (dot-separated identifiers).

        Raises
        ------
        LabelError
            It is not (one line naming it).
        """
        if not isinstance(text, str) or not _NAME_RE.fullmatch(text):
            raise LabelError(
                f"invalid {what} label {text!r}: expected dot-separated identifiers ([A-Za-z_][A-Za-z0-9_]*)"
            )
        return text

    @staticmethod
    def expand(name: str, size: int) -> list[str]:
        """The scalar labels of a vector signal ``name`` of ``size`` components.

        Parameters
        ----------
        name : str
            The signal's label (it may carry its own index, ``im.damping[3]``, when size is 1).
        size : int
            Number of scalar components.

        Returns
        -------
        list of str
            ``[name]`` for size 1, else ``name[0]`` .. ``name[size-1]``.
        """
        return [name] if size == 1 else [str(Label(name, i)) for i in range(size)]

    def __str__(self) -> str:
        return self.name if self.index is None else f"{self.name}[{self.index}]"


_EXPECTED = "expected LABEL or LABEL[INDEX], LABEL dot-separated identifiers ([A-Za-z_][A-Za-z0-9_]*)"
