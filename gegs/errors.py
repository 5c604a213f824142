"""User-facing errors.

Every problem a user can cause (a bad file, a wrong field, an impossible request) is raised as a
:class:`GegsError` subclass whose message is one line naming the file, the field, what was expected
and what was found. The CLI prints that line and exits non-zero; the app turns it into a 4xx JSON
error. Anything else that escapes is a bug in GeGS.
"""

from __future__ import annotations

from pathlib import Path


class GegsError(Exception):
    """Base class for errors that are the user's to fix; ``str(err)`` is a complete one-line message."""


class InputError(GegsError):
    """A file or array the user gave us is unusable.

    Args:
        source: the file (or a label such as ``"upload 'src'"``) the problem is in.
        problem: what is wrong, in a few words.
        expected: what we needed (optional).
        got: what we found (optional).
        field: the key, column or header field at fault (optional).
    """

    def __init__(
        self,
        source: str | Path | None,
        problem: str,
        *,
        expected: object | None = None,
        got: object | None = None,
        field: str | None = None,
    ) -> None:
        self.source = str(source) if source is not None else None
        self.problem = problem
        self.expected = expected
        self.got = got
        self.field = field
        super().__init__(self._format())

    def _format(self) -> str:
        where = self.source or "input"
        if self.field:
            where += f" [{self.field}]"
        msg = f"{where}: {self.problem}"
        extra = []
        if self.expected is not None:
            extra.append(f"expected {self.expected}")
        if self.got is not None:
            extra.append(f"got {self.got}")
        if extra:
            msg += " (" + ", ".join(extra) + ")"
        return msg


class ConfigError(GegsError):
    """A configuration value is out of its allowed range or of the wrong type."""
