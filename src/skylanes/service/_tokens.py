"""OAuth access tokens of peer USSs, as ASTM F3548 has them: RS256 JWTs with scopes.

A peer calls ``/uss/v1`` with ``Authorization: Bearer JWT``. The token must be signed
with RS256 by a key of the configured public key (a PEM file) or key set (a JWKS file),
name this USS as its audience, carry an expiry that has not passed and a subject (the
peer), and grant the scope the route asks for (its ``scope`` claim: scopes separated by
spaces, as OAuth 2.0 writes them). A token that fails any check but the scope is
refused with 401; one without the scope with 403.

PyJWT and ``cryptography`` are imported when a key is configured (a USS without one
refuses every token before reading it, and starts without them).

Examples
--------
>>> from skylanes.service._tokens import scopes_of
>>> sorted(scopes_of({"scope": "utm.strategic_coordination utm.conformance_monitoring_sa"}))
['utm.conformance_monitoring_sa', 'utm.strategic_coordination']
"""

from __future__ import annotations

import importlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

from skylanes.errors import ForbiddenError, ParameterError, UnauthorizedError

if TYPE_CHECKING:
    from collections.abc import Collection

    from cryptography.hazmat.primitives.asymmetric.rsa import RSAPublicKey

    from skylanes.service.settings import ServiceSettings

__all__ = ["ALGORITHM", "Peer", "TokenVerifier", "scopes_of"]

logger = logging.getLogger(__name__)

ALGORITHM = "RS256"
"""The only signature algorithm accepted (F3548's)."""


@dataclass(frozen=True)
class Peer:
    """A peer USS whose token was accepted: its subject and the scopes it holds."""

    subject: str
    scopes: frozenset[str]


def scopes_of(claims: dict[str, Any]) -> frozenset[str]:
    """The scopes a token's claims grant (``scope``: a string of names, or a list)."""
    raw = claims.get("scope", claims.get("scp", ""))
    if isinstance(raw, str):
        return frozenset(raw.split())
    if isinstance(raw, list):
        return frozenset(s for s in raw if isinstance(s, str))
    return frozenset()


def _read(path: Path, what: str) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        msg = f"cannot read the {what} {str(path)!r}: {exc.__class__.__name__}"
        raise ParameterError(msg) from exc


def _pem_key(path: Path) -> RSAPublicKey:
    from cryptography.hazmat.primitives.asymmetric.rsa import RSAPublicKey
    from cryptography.hazmat.primitives.serialization import load_pem_public_key

    try:
        key = load_pem_public_key(_read(path, "public key file").encode())
    except ValueError as exc:
        msg = f"{str(path)!r} holds no PEM public key"
        raise ParameterError(msg) from exc
    if not isinstance(key, RSAPublicKey):
        msg = f"{str(path)!r} holds no RSA public key (F3548's tokens are RS256)"
        raise ParameterError(msg)
    return key


def _jwks(path: Path) -> dict[str | None, Any]:
    import jwt

    text = _read(path, "JWKS file")
    try:
        keys = jwt.PyJWKSet.from_json(text).keys
    except (jwt.PyJWKSetError, jwt.InvalidKeyError, json.JSONDecodeError, ValueError) as exc:
        msg = f"{str(path)!r} is not a JWKS with an RSA key: {exc}"
        raise ParameterError(msg) from exc
    found = {k.key_id: k.key for k in keys if k.key_type == "RSA"}
    if not found:
        msg = f"{str(path)!r} holds no RSA key"
        raise ParameterError(msg)
    return found


class TokenVerifier:
    """Checks peers' bearer tokens against the configured keys and audience.

    Parameters
    ----------
    settings
        The service settings: ``uss_public_key`` or ``uss_jwks`` (neither: every token is
        refused), ``uss_audience`` (by default the host of ``uss_base_url``) and
        ``uss_issuer``.

    Raises
    ------
    ParameterError
        A key file that cannot be read or holds no RSA public key.
    """

    def __init__(self, settings: ServiceSettings) -> None:
        self._keys: dict[str | None, Any] = {}
        if settings.uss_public_key is not None:
            self._keys[None] = _pem_key(Path(settings.uss_public_key))
        if settings.uss_jwks is not None:
            self._keys.update(_jwks(Path(settings.uss_jwks)))
        if self._keys:  # (now rather than on the first token: see the module's docstring)
            importlib.import_module("jwt")
        self.audience = settings.uss_audience or urlsplit(settings.uss_base_url).hostname or ""
        self.issuer = settings.uss_issuer

    @property
    def configured(self) -> bool:
        """Whether any key is configured (else every token is refused)."""
        return bool(self._keys)

    def _key_for(self, token: str) -> Any:  # noqa: ANN401 - a key of cryptography's
        import jwt  # (imported with the configured key: see the module's docstring)

        try:
            header = jwt.get_unverified_header(token)
        except jwt.DecodeError as exc:
            msg = f"the bearer token is not a JWT: {exc}"
            raise UnauthorizedError(msg) from exc
        if header.get("alg") != ALGORITHM:
            msg = f"the token must be signed with {ALGORITHM}, not {header.get('alg')!r}"
            raise UnauthorizedError(msg)
        kid = header.get("kid")
        if isinstance(kid, str) and kid in self._keys:
            return self._keys[kid]
        if None in self._keys:  # (the PEM key signs tokens with any or no key id)
            return self._keys[None]
        if kid is None and len(self._keys) == 1:
            return next(iter(self._keys.values()))
        msg = f"no configured key has the token's key id {kid!r}"
        raise UnauthorizedError(msg)

    def verify(self, authorization: str | None, scopes: Collection[str]) -> Peer:
        """The peer whose token is in ``authorization``, holding one of ``scopes``.

        Raises
        ------
        UnauthorizedError
            No bearer token, no key configured, or a token that is malformed, signed by
            another key or algorithm, for another audience or issuer, expired, not yet
            valid, or without an expiry or a subject (401).
        ForbiddenError
            A valid token that grants none of ``scopes`` (403).
        """
        scheme, _, token = (authorization or "").strip().partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token:
            msg = "missing access token: send 'Authorization: Bearer JWT'"
            raise UnauthorizedError(msg)
        if not self._keys:
            msg = (
                "this USS verifies no peer tokens: configure uss_public_key or uss_jwks "
                "(docs/f3548.md)"
            )
            raise UnauthorizedError(msg)
        key = self._key_for(token)
        import jwt

        try:
            claims = jwt.decode(
                token,
                key,
                algorithms=[ALGORITHM],
                audience=self.audience,
                issuer=self.issuer,
                options={"require": ["exp", "aud", "sub"]},
            )
        except jwt.InvalidTokenError as exc:
            msg = f"invalid access token: {exc}"
            raise UnauthorizedError(msg) from exc
        subject = claims.get("sub")
        if not isinstance(subject, str) or not subject:
            msg = "invalid access token: its subject (sub) names no USS"
            raise UnauthorizedError(msg)
        held = scopes_of(claims)
        if not held.intersection(scopes):
            need = " or ".join(sorted(scopes))
            msg = f"the access token does not grant the scope {need}"
            raise ForbiddenError(msg)
        return Peer(subject, held)
