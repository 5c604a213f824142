"""Writing files so that a crash or a failed write never leaves a torn one: :func:`atomic_write`.

The content goes to a temporary file beside the target (``.<name>.<random>.tmp``, same folder, so the
rename stays on one file system), is flushed to disk, and only then renamed over the target with
``os.replace`` (atomic on POSIX and Windows). A reader sees the old file or the new one, never a part.
If anything fails (the writer raises, the disk is full, the process is interrupted by an exception)
the temporary file is removed and the target is left as it was. A hard kill can leave a stray
``.*.tmp`` beside the target; folders that take uploads sweep those at start (``app.pairs``).
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def atomic_write(path: str | Path, content: bytes | str | Callable[[BinaryIO], object], mode: int = 0o666) -> Path:
    """Write ``content`` to ``path`` atomically (see the module docstring) and return ``path``.

    Args:
        path: the target; its folder must exist.
        content: the bytes, a str (written as UTF-8), or a function that writes to the open binary file
            it is given (``lambda f: np.savez(f, **arrays)``, ``lambda f: torch.save(obj, f)``).
        mode: the new file's permissions before the umask; ``0o600`` for what a user uploaded or a job
            holds (the pair store and the job store), as their ``mkstemp`` writes had.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), mode)
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(content):
                content(f)
            else:
                f.write(content.encode("utf-8") if isinstance(content, str) else content)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
