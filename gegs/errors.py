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


def clip_token(text: object, limit: int = 60, *, grouped: bool = True) -> str:
    """``text`` as it may be quoted in an error message: at most ``limit`` characters, then
    ``"... (N characters)"`` (N with thousands separators unless ``grouped=False``).

    The one clipping rule for everything an error message echoes (file tokens, client values, the
    first line of another error): quoting a 900 KB token whole makes a 900 KB "one-line" message that
    clients, logs and the regexes run over messages downstream choke on.
    """
    s = str(text)
    if len(s) <= limit:
        return s
    return f"{s[:limit]}... ({len(s):,} characters)" if grouped else f"{s[:limit]}... ({len(s)} characters)"


def exception_line(exc: BaseException, limit: int = 200) -> str:
    """``exc`` as one bounded line for an error message: its first non-blank line (its type's name when
    it has none), clipped by :func:`clip_token`."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return clip_token(lines[0] if lines else type(exc).__name__, limit)
