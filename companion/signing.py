"""MAVLink 2 signing keys: 32 bytes, stored raw or as 64 hex digits. The key is never logged.

The one reader of key files for the companion, the bridge and the console.
"""
from __future__ import annotations

import os
import secrets
from pathlib import Path


class SigningKeyError(ValueError):
    """A key file that cannot be used; the message names the file, never the key."""


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """The key in a file (32 raw bytes, or 64 hex digits with optional whitespace)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key file {p}: cannot read: {exc.strerror}") from None
    try:
        return parse_signing_key(raw)
    except SigningKeyError as exc:
        raise SigningKeyError(f"signing key file {p}: {exc}") from None


def parse_signing_key(raw: bytes | str) -> bytes:
    """32 raw bytes, or 64 hex digits (as bytes or str, surrounding whitespace ignored)."""
    if isinstance(raw, str):
        raw = raw.encode("ascii", errors="replace")
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) == 32:
        return bytes(raw)
    raise SigningKeyError(f"a key is 32 bytes (raw) or 64 hex digits, got {len(raw)} bytes")


def write_signing_key(path: str | os.PathLike[str]) -> Path:
    """A fresh random key as 64 hex digits, readable by the owner only."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")
    return p
