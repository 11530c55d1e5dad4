"""Bounded file reads for the loaders (course, config, ``.params``, model and manifest).

Every file the daemon reads at start-up is small and comes from the operator; a size limit
checked before the read keeps a wrong path (a log, a device node, a model where a config was
meant) from being read into memory whole. The limit is checked on ``stat``; the file is then read
once (a file growing in between is read as it is then: these are not adversarial inputs).

Each loader passes its own exception type, so its callers keep catching what they caught; the
messages name the path and what the file is meant to be:

    <path>: cannot read <what>: <what> not found
    <path>: cannot read <what>: <OS reason>
    <path>: <what> too large: <n> bytes, more than <limit>
    <path>: <what> is not UTF-8 text: <reason>          (read_bounded_text only)
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

ErrorFactory = Callable[[str], Exception]


def read_bounded(path: str | Path, limit_bytes: int, what: str, error: ErrorFactory) -> bytes:
    """The bytes of ``path`` if it is at most ``limit_bytes`` long; else ``error(message)``."""
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError as e:
        raise _unreadable(p, what, e, error) from None
    if size > limit_bytes:
        raise error(f"{p}: {what} too large: {size} bytes, more than {limit_bytes}")
    try:
        return p.read_bytes()
    except OSError as e:
        raise _unreadable(p, what, e, error) from None


def _unreadable(p: Path, what: str, e: OSError, error: ErrorFactory) -> Exception:
    reason = f"{what} not found" if isinstance(e, FileNotFoundError) else (e.strerror or str(e))
    return error(f"{p}: cannot read {what}: {reason}")


def read_bounded_text(path: str | Path, limit_bytes: int, what: str,
                      error: ErrorFactory) -> str:
    """:func:`read_bounded`, decoded as UTF-8."""
    data = read_bounded(path, limit_bytes, what, error)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{Path(path)}: {what} is not UTF-8 text: {e}") from None
