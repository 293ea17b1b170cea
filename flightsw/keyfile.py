"""The platform's key file: 32 random bytes as 64 hex digits, readable by its owner only.

One file per platform (``ground keygen`` writes it) serves the command link
(:mod:`flightsw.service.link`: the link key) and the pose input (``pose.key_file``:
the pose-signing key derived from it, :func:`flightsw.wire.pose_key`). Here, below
every layer, so that both read it the same way; ``flightsw.service.read_key`` is
this one.
"""

from __future__ import annotations

import secrets
from pathlib import Path

__all__ = ["read_key", "new_key", "KEY_BYTES"]

KEY_BYTES = 32


def new_key() -> bytes:
    """A new key: 32 bytes from the operating system's random source."""
    return secrets.token_bytes(KEY_BYTES)


def read_key(path: str | Path) -> bytes:
    """A key file: 64 hex digits (``ground keygen``), whitespace ignored. Like ssh with
    a private key, a file that others than its owner can read or write is refused:
    whoever can read the key can command the platform (and sign its poses).

    Raises ValueError, one line naming the file, what was expected and what was found."""
    path = Path(path)
    try:
        mode = path.stat().st_mode & 0o777
        text = path.read_text(encoding="ascii").strip()
    except OSError as exc:
        raise ValueError(f"{path}: expected a readable key file, got: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: expected a key of 64 hex digits, got binary data") from None
    if mode & 0o077:
        raise ValueError(f"{path}: expected mode 0600 or stricter (the key readable by its "
                         f"owner only), got {mode:04o}; chmod 600 {path}")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"{path}: expected a key of 64 hex digits, got something else") from None
    if len(key) != KEY_BYTES:
        raise ValueError(f"{path}: expected a key of 64 hex digits, got {len(text)} characters")
    return key
