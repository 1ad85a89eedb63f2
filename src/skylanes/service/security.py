"""API keys: ``sky.<key id>.<secret>``; only a SHA-256 hash of the secret is stored.

The key id finds the operator; the secret's hash is compared in constant time
(:func:`hmac.compare_digest`). Secrets carry 256 bits of randomness, so a fast hash is
enough (no password stretching is needed for random keys).

Examples
--------
>>> key, key_id, digest = new_key()
>>> parse_key(key)[0] == key_id, verify_secret(parse_key(key)[1], digest)
(True, True)
>>> parse_key("sky.abc")
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

__all__ = ["hash_secret", "new_key", "parse_key", "verify_secret"]

_PREFIX = "sky"


def hash_secret(secret: str) -> str:
    """The hex SHA-256 of a key's secret part."""
    return hashlib.sha256(secret.encode()).hexdigest()


def new_key() -> tuple[str, str, str]:
    """A fresh key: ``(key, key id, hash of its secret)``."""
    key_id = secrets.token_hex(8)
    secret = secrets.token_urlsafe(32)
    return f"{_PREFIX}.{key_id}.{secret}", key_id, hash_secret(secret)


def parse_key(key: str) -> tuple[str, str] | None:
    """``(key id, secret)`` of a well-formed key, else ``None``."""
    parts = key.split(".")
    if len(parts) != 3 or parts[0] != _PREFIX or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def verify_secret(secret: str, digest: str) -> bool:
    """Whether ``secret`` hashes to ``digest``, compared in constant time."""
    return hmac.compare_digest(hash_secret(secret).encode(), digest.encode())
