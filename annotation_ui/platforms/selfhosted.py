"""Self-hosted crowd: invite links that carry a signed worker token.

The worker id is never taken from a bare URL parameter. An invite token is an
itsdangerous ``URLSafeTimedSerializer`` signature over ``{"w": worker_id, "i":
invite id}`` (plus an optional maximum age; otherwise ``INVITE_MAX_AGE_S``),
made with the app's ``SECRET_KEY`` and a salt that keeps these tokens from
being valid anywhere else the key signs things. One invite is revoked by its id
(the app's ``invites`` table); a new ``SECRET_KEY`` revokes them all.
"""

from __future__ import annotations

import re
import secrets
from typing import Mapping
from urllib.parse import parse_qs, urlencode, urlsplit

from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer

from .base import Arrival, CrowdPlatform, PlatformConfigError, PlatformError

INVITE_SALT = "talk2nav.invite.v1"
TOKEN_PARAM = "token"
# Letters, digits and a few separators; short enough for a log line and a URL.
WORKER_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.@-]{0,63}")
INVITE_ID_RE = re.compile(r"[A-Za-z0-9_-]{8,32}")
# Parameters that would name a worker without proof; seeing one alone means a forged link.
_UNSIGNED_ID_PARAMS = ("worker_id", "workerId", "worker", "PROLIFIC_PID")


def _serializer(secret: str, salt: str = INVITE_SALT) -> URLSafeTimedSerializer:
    if not secret:
        msg = "SECRET_KEY is empty; set it in the app config or the environment to sign invite tokens."
        raise PlatformConfigError(msg)
    return URLSafeTimedSerializer(secret, salt=salt)


def check_worker_id(worker_id: str) -> str:
    """Return ``worker_id`` when it is a valid self-hosted id; else raise ``PlatformConfigError``."""
    if not isinstance(worker_id, str) or not WORKER_ID_RE.fullmatch(worker_id):
        msg = (
            f"Worker id {worker_id!r} is not valid; use 1-64 letters, digits, '_', '.', '@' or '-', "
            "starting with a letter or digit."
        )
        raise PlatformConfigError(msg)
    return worker_id


def new_invite_id() -> str:
    return secrets.token_urlsafe(12)


def make_invite_token(worker_id: str, secret: str, *, max_age_s: int | None = None, salt: str = INVITE_SALT,
                      invite_id: str | None = None) -> str:
    """Return a signed, URL-safe invite token for ``worker_id``.

    The token carries an invite id (``invite_id``, or a new random one), so this
    one invite can be revoked (``annotation_ui revoke-invite``); ``max_age_s`` makes
    it expire that many seconds after it was made (else the app's ``INVITE_MAX_AGE_S``).
    """
    check_worker_id(worker_id)
    if max_age_s is not None and (not isinstance(max_age_s, int) or max_age_s <= 0):
        msg = f"max_age_s must be a positive number of seconds, got {max_age_s!r}."
        raise PlatformConfigError(msg)
    if invite_id is not None and not INVITE_ID_RE.fullmatch(invite_id):
        msg = f"invite_id must be 8-32 URL-safe characters, got {invite_id!r}."
        raise PlatformConfigError(msg)
    payload = {"w": worker_id, "i": invite_id or new_invite_id()}
    if max_age_s is not None:
        payload["m"] = max_age_s
    return _serializer(secret, salt).dumps(payload)


def read_invite(token: str, secret: str, *, max_age_s: int | None = None,
                salt: str = INVITE_SALT) -> tuple[str, str | None]:
    """Return ``(worker id, invite id)`` of a valid ``token``; raise ``PlatformError`` otherwise.

    The token's own maximum age wins; ``max_age_s`` is the default for tokens made without one.
    """
    ser = _serializer(secret, salt)
    try:
        payload = ser.loads(token)
        age = payload.get("m", max_age_s) if isinstance(payload, dict) else None
        if age is not None:
            payload = ser.loads(token, max_age=age)
    except SignatureExpired as e:
        msg = "This invitation link has expired. Please ask the organisers for a new one."
        raise PlatformError(msg) from e
    except BadSignature as e:
        msg = "This invitation link is not valid. Please use the exact link you were sent."
        raise PlatformError(msg) from e
    worker_id = payload.get("w") if isinstance(payload, dict) else None
    if not isinstance(worker_id, str) or not WORKER_ID_RE.fullmatch(worker_id):
        msg = "This invitation link is not valid. Please use the exact link you were sent."
        raise PlatformError(msg)
    invite_id = payload.get("i")
    if not (isinstance(invite_id, str) and INVITE_ID_RE.fullmatch(invite_id)):
        invite_id = None
    return worker_id, invite_id


def read_invite_token(token: str, secret: str, *, max_age_s: int | None = None, salt: str = INVITE_SALT) -> str:
    """Return the worker id inside a valid ``token``; raise ``PlatformError`` otherwise."""
    return read_invite(token, secret, max_age_s=max_age_s, salt=salt)[0]


def invite_id_of(token_or_link: str, secret: str, *, salt: str = INVITE_SALT) -> tuple[str, str] | None:
    """Return ``(worker id, invite id)`` of an invite token or link signed with ``secret``, expired or not.

    None when it is neither.
    """
    token = token_or_link.strip()
    if "?" in token or token.startswith("http"):
        token = (parse_qs(urlsplit(token).query).get(TOKEN_PARAM) or [""])[0]
    try:
        payload = _serializer(secret, salt).loads(token)
    except BadSignature:
        return None
    if not isinstance(payload, dict) or not isinstance(payload.get("i"), str) or not isinstance(payload.get("w"), str):
        return None
    return payload["w"], payload["i"]


def invite_url(base_url: str, worker_id: str, secret: str, *, max_age_s: int | None = None, path: str = "/",
               invite_id: str | None = None) -> str:
    """Return the invite link for ``worker_id``: ``<base_url><path>?token=<signed token>``."""
    token = make_invite_token(worker_id, secret, max_age_s=max_age_s, invite_id=invite_id)
    return f"{base_url.rstrip('/')}/{path.lstrip('/')}?{urlencode({TOKEN_PARAM: token})}"


class SelfHostedPlatform(CrowdPlatform):
    """Invite-link workers; the default platform."""

    name = "selfhosted"
    frame_ancestors = ("'self'",)

    def __init__(self, secret: str, *, max_age_s: int | None = None, thanks_url: str = "/thanks",
                 salt: str = INVITE_SALT):
        _serializer(secret, salt)  # fail at start-up, not on the first worker
        self._secret = secret
        self._salt = salt
        self.max_age_s = max_age_s
        self.thanks_url = thanks_url

    def __repr__(self) -> str:  # never show the secret
        return f"SelfHostedPlatform(max_age_s={self.max_age_s!r}, thanks_url={self.thanks_url!r})"

    @classmethod
    def from_settings(cls, settings: Mapping) -> "SelfHostedPlatform":
        max_age = settings.get("INVITE_MAX_AGE_S")
        if max_age is not None:
            try:
                max_age = int(max_age)
            except (TypeError, ValueError):
                max_age = 0
            if max_age <= 0:
                msg = ("INVITE_MAX_AGE_S must be a positive number of seconds, got "
                       f"{settings.get('INVITE_MAX_AGE_S')!r}; "
                       "invites always expire (to end them sooner, use revoke-invite or rotate-secret).")
                raise PlatformConfigError(msg)
        return cls(
            settings.get("SECRET_KEY") or "",
            max_age_s=max_age,
            thanks_url=settings.get("SELFHOSTED_THANKS_URL") or "/thanks",
            salt=settings.get("INVITE_SALT") or INVITE_SALT,
        )

    def make_token(self, worker_id: str, *, max_age_s: int | None = None) -> str:
        return make_invite_token(worker_id, self._secret, max_age_s=max_age_s, salt=self._salt)

    def arrival(self, args: Mapping[str, str]) -> Arrival:
        token = args.get(TOKEN_PARAM)
        if not token:
            if any(args.get(k) for k in _UNSIGNED_ID_PARAMS):
                msg = "This link names a worker without an invitation token. Please use the exact link you were sent."
            else:
                msg = "This page needs your invitation link. Please open the link you were sent."
            raise PlatformError(msg)
        if not isinstance(token, str) or len(token) > 512:
            msg = "This invitation link is not valid. Please use the exact link you were sent."
            raise PlatformError(msg)
        worker_id, invite_id = read_invite(token, self._secret, max_age_s=self.max_age_s, salt=self._salt)
        return Arrival(
            platform=self.name,
            worker_id=worker_id,
            preview=False,
            external_assignment_id=None,
            external_task_id=None,
            submit_to=None,
            invite_id=invite_id,
        )

    def completion(self, arrival: Arrival, *, local_assignment_id: str, answer: Mapping[str, str]) -> dict:
        url = self.thanks_url.replace("{assignment}", local_assignment_id)
        return {"kind": "redirect", "url": url}
