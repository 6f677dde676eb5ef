"""MAVLink 2 message signing with a 32-byte secret key from a file.

The key file holds the 32 raw bytes, or 64 hexadecimal characters (optionally with a
trailing newline) - the two forms people keep keys in. With signing on, every frame we
send is signed and every unsigned (or wrongly signed) frame we receive is dropped, so an
attacker without the key can neither command us nor feed us vehicle state. RADIO_STATUS
is the one unsigned message accepted: radios inject it without knowing the key.
"""
from __future__ import annotations

import os
import string

KEY_BYTES = 32
RADIO_STATUS_ID = 109


class SigningKeyError(ValueError):
    """The key file is missing or not a 32-byte key; the message says what to do."""


def load_key(path) -> bytes:
    try:
        with open(path, "rb") as f:
            raw = f.read(1024)
    except OSError as exc:
        raise SigningKeyError(f"cannot read the signing key file {str(path)!r} ({exc.strerror}); "
                              "give a file with the 32-byte key.") from exc
    if len(raw) == KEY_BYTES:
        return raw
    text = raw.strip()
    if len(text) == 2 * KEY_BYTES and all(chr(c) in string.hexdigits for c in text):
        return bytes.fromhex(text.decode())
    raise SigningKeyError(f"the signing key file {str(path)!r} holds {len(raw)} bytes; it must hold exactly "
                          "32 raw bytes or 64 hex characters.")


def _allow_unsigned(mav, msgid: int) -> bool:
    return msgid == RADIO_STATUS_ID


def enable(conn, key: bytes, *, link_id: int | None = None) -> None:
    """Sign what `conn` sends and refuse unsigned frames it receives (pymavlink's signing)."""
    if len(key) != KEY_BYTES:
        raise SigningKeyError(f"a signing key has {KEY_BYTES} bytes, this one {len(key)}.")
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=_allow_unsigned,
                       link_id=link_id if link_id is not None else (os.getpid() & 0xFF))
