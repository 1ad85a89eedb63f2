"""Access tokens this USS sends to the DSS and to its peers (ASTM F3548's OAuth).

F3548 calls carry ``Authorization: Bearer <JWT>``, a token whose audience is the host
called and whose scope is the one the route needs (``utm.strategic_coordination`` for
everything here). :class:`TokenSource` gets them in one of four ways (``dss_auth``):

- ``oauth``: the OAuth 2.0 client-credentials grant at ``dss_token_url`` (a form POST
  with ``grant_type``, ``scope`` and ``audience``; ``dss_client_id`` and
  ``dss_client_secret`` by HTTP basic authentication);
- ``dummy_oauth``: InterUSS's dummy OAuth server (the one its test environment and
  mock_uss use): ``GET dss_token_url?grant_type=client_credentials&scope=...&
  intended_audience=...&issuer=...&sub=...``;
- ``private_key``: signed here (RS256) with the PEM key ``dss_private_key``, for a
  deployment whose DSS and peers trust this USS's own key;
- ``static``: ``dss_token`` as it is, for every call.

A token is kept until 30 s before its expiry (``expires_in``, else its ``exp`` claim).

PyJWT and ``cryptography`` are imported when a token is signed or read here, not when
the service starts (as in :mod:`skylanes.service._tokens`).
"""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import httpx

from skylanes.errors import DssUnavailableError, ParameterError

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.rsa import RSAPrivateKey

    from skylanes.service.settings import ServiceSettings

__all__ = ["TOKEN_LIFETIME_S", "TokenSource", "audience_of"]

TOKEN_LIFETIME_S = 300
"""The lifetime of a token signed here (``private_key``), seconds."""

_MARGIN_S = 30.0


def audience_of(url: str) -> str:
    """The audience of a call to ``url``: its host, as F3548 names USSs and DSSs.

    Examples
    --------
    >>> audience_of("https://dss.example.com:8082/dss/v1/operational_intent_references/q")
    'dss.example.com'
    """
    return urlsplit(url).hostname or url


class TokenSource:
    """Bearer tokens for the calls this USS makes, per audience and scope.

    Parameters
    ----------
    settings
        The service's settings (``dss_auth`` and the fields it names).
    http
        The HTTP client the token endpoint is called with.

    Raises
    ------
    ParameterError
        The settings lack what ``dss_auth`` needs, or the private key cannot be read.
    """

    def __init__(self, settings: ServiceSettings, http: httpx.Client) -> None:
        self.mode = settings.dss_auth
        self.subject = settings.dss_subject or settings.uss_manager
        self._settings = settings
        self._http = http
        self._lock = threading.Lock()
        self._kept: dict[tuple[str, str], tuple[float, str]] = {}
        self._key: RSAPrivateKey | None = None
        needs = {
            "oauth": ("dss_token_url",),
            "dummy_oauth": ("dss_token_url",),
            "private_key": ("dss_private_key",),
            "static": ("dss_token",),
        }[self.mode]
        missing = [n for n in needs if getattr(settings, n) is None]
        if missing:
            msg = f"dss_auth={self.mode} needs {', '.join(missing)}"
            raise ParameterError(msg)
        if self.mode == "private_key":
            self._key = _private_key(str(settings.dss_private_key))

    def header(self, url: str, scope: str) -> dict[str, str]:
        """The ``Authorization`` header of a call to ``url`` that needs ``scope``.

        Raises
        ------
        DssUnavailableError
            The token endpoint did not give a token.
        """
        return {"Authorization": f"Bearer {self.token(audience_of(url), scope)}"}

    def token(self, audience: str, scope: str) -> str:
        """A token for ``audience`` with ``scope`` (kept, or got now)."""
        if self.mode == "static":
            return str(self._settings.dss_token)
        now = time.time()
        with self._lock:
            kept = self._kept.get((audience, scope))
            if kept is not None and kept[0] - _MARGIN_S > now:
                return kept[1]
        expires, token = self._new(audience, scope, now)
        with self._lock:
            self._kept[(audience, scope)] = (expires, token)
        return token

    def _new(self, audience: str, scope: str, now: float) -> tuple[float, str]:
        if self._key is not None:
            import jwt

            claims = {
                "iss": self._settings.dss_subject or self._settings.uss_manager,
                "sub": self.subject,
                "aud": audience,
                "scope": scope,
                "iat": int(now),
                "exp": int(now) + TOKEN_LIFETIME_S,
                "jti": str(uuid.uuid4()),
            }
            return now + TOKEN_LIFETIME_S, jwt.encode(claims, self._key, algorithm="RS256")
        url = str(self._settings.dss_token_url)
        try:
            if self.mode == "dummy_oauth":
                params = {
                    "grant_type": "client_credentials",
                    "scope": scope,
                    "intended_audience": audience,
                    "issuer": audience_of(url),
                    "sub": self.subject,
                }
                answer = self._http.get(url, params=params)
            else:
                s = self._settings
                form = {"grant_type": "client_credentials", "scope": scope, "audience": audience}
                if s.dss_client_id is None:
                    answer = self._http.post(url, data=form)
                else:
                    auth = httpx.BasicAuth(s.dss_client_id, s.dss_client_secret or "")
                    answer = self._http.post(url, data=form, auth=auth)
            answer.raise_for_status()
            body: dict[str, Any] = answer.json()
            token = str(body["access_token"])
        except (httpx.HTTPError, ValueError, KeyError, TypeError) as exc:
            msg = f"no access token from {url}: {type(exc).__name__}: {str(exc)[:200]}"
            raise DssUnavailableError(msg) from exc
        return now + _lifetime(body, token), token


def _lifetime(body: dict[str, Any], token: str) -> float:
    """Seconds a token lives: ``expires_in``, else its ``exp`` claim, else 60."""
    expires_in = body.get("expires_in")
    if isinstance(expires_in, int | float) and expires_in > 0:
        return float(expires_in)
    import jwt

    try:
        claims = jwt.decode(token, options={"verify_signature": False})
        return max(0.0, float(claims["exp"]) - time.time())
    except (jwt.PyJWTError, KeyError, TypeError, ValueError):
        return 60.0


def _private_key(path: str) -> RSAPrivateKey:
    from cryptography.hazmat.primitives.asymmetric.rsa import RSAPrivateKey
    from cryptography.hazmat.primitives.serialization import load_pem_private_key

    try:
        key = load_pem_private_key(Path(path).read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        msg = f"dss_private_key {path!r} cannot be read as a PEM private key: {exc}"
        raise ParameterError(msg) from exc
    if not isinstance(key, RSAPrivateKey):
        msg = f"dss_private_key {path!r} is not an RSA key (F3548 signs with RS256)"
        raise ParameterError(msg)
    return key
