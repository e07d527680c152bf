"""Prolific: the arrival from URL parameters, the completion redirect, and an API client.

Facts (Prolific's API reference):
- A study's ``external_study_url`` carries ``{{%PROLIFIC_PID%}}``, ``{{%STUDY_ID%}}`` and
  ``{{%SESSION_ID%}}`` placeholders; Prolific fills them with 24-hex ids.
- On completion the participant is sent to
  ``https://app.prolific.com/submissions/complete?cc=<completion code>``.
- The API is ``https://api.prolific.com/api/v1/`` with ``Authorization: Token <token>``.
  Studies: ``POST studies/`` (created as a draft, UNPUBLISHED), ``POST studies/{id}/transition/``
  with ``{"action": "PUBLISH"}``. Submissions: ``GET submissions/?study=...`` (paged),
  ``POST submissions/{id}/transition/`` with ``APPROVE`` or ``REJECT`` (a message of at least
  100 characters and a ``rejection_category``); that transition is idempotent.
  Bonuses: ``POST submissions/bonus-payments/`` sets one up from ``csv_bonuses``
  (``participant_id,amount`` lines, amounts in pounds/dollars), ``POST bulk-bonus-payments/{id}/pay/``
  pays it and is NOT idempotent, so this client records every bonus in a ledger file and
  never sends a second pay request for one set-up.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping
from urllib.parse import urlencode, urlsplit

import requests

from core.io import write_json
from core.retry import retry_after_s

from .base import Arrival, CrowdPlatform, PlatformConfigError, PlatformError, check_text_param

log = logging.getLogger(__name__)

API_BASE = "https://api.prolific.com/api/v1/"
PROLIFIC_ORIGIN = "https://app.prolific.com"
COMPLETE_URL = PROLIFIC_ORIGIN + "/submissions/complete"
PROLIFIC_ID_RE = re.compile(r"[0-9a-f]{24}")
COMPLETION_CODE_RE = re.compile(r"[A-Za-z0-9]{4,32}")
PLACEHOLDERS = {"PROLIFIC_PID": "{{%PROLIFIC_PID%}}", "STUDY_ID": "{{%STUDY_ID%}}", "SESSION_ID": "{{%SESSION_ID%}}"}
REJECTION_CATEGORIES = frozenset({
    "TOO_QUICKLY", "TOO_SLOWLY", "FAILED_INSTRUCTIONS", "INCOMP_LONGITUDINAL", "FAILED_CHECK",
    "LOW_EFFORT", "MALINGERING", "NO_CODE", "BAD_CODE", "NO_DATA", "UNSUPP_DEVICE", "OTHER",
})
MIN_REJECT_MESSAGE = 100
#: PROLIFIC_VERIFY_ARRIVAL: ask the API on arrival (check: let in when it cannot be
#: asked; require: turn away), never (off), or check when PROLIFIC_TOKEN is set (auto).
VERIFY_MODES = ("auto", "off", "check", "require")


class ProlificPlatform(CrowdPlatform):
    """Participants who arrive from a Prolific study."""

    name = "prolific"
    # Prolific sends participants to the study URL in their own tab; nothing frames us.
    frame_ancestors = ("'self'",)
    # The completion redirect follows a form post, and form-action governs it.
    form_targets = (PROLIFIC_ORIGIN,)

    #: How many confirmed (participant, session) pairs each process remembers (a reload asks no API).
    VERIFIED_CACHE = 4096

    def __init__(self, completion_code: str, *, study_ids: tuple[str, ...] = (), verify: str = "off",
                 client_factory: Callable[[], "ProlificClient"] | None = None):
        if not isinstance(completion_code, str) or not COMPLETION_CODE_RE.fullmatch(completion_code):
            msg = (
                f"PROLIFIC_COMPLETION_CODE must be 4-32 letters or digits (the study's COMPLETED code), "
                f"got {completion_code!r}."
            )
            raise PlatformConfigError(msg)
        for sid in study_ids:
            if not PROLIFIC_ID_RE.fullmatch(sid):
                msg = f"PROLIFIC_STUDY_IDS holds {sid!r}, which is not a 24-hex Prolific study id."
                raise PlatformConfigError(msg)
        if verify not in VERIFY_MODES:
            msg = f"PROLIFIC_VERIFY_ARRIVAL must be one of {', '.join(VERIFY_MODES)}, got {verify!r}."
            raise PlatformConfigError(msg)
        if verify != "off" and client_factory is None:
            msg = "PROLIFIC_VERIFY_ARRIVAL needs the Prolific API: set PROLIFIC_TOKEN in the environment."
            raise PlatformConfigError(msg)
        self.completion_code = completion_code
        self.study_ids = tuple(study_ids)
        self.verify = verify
        self._client_factory = client_factory
        self._verified: dict[tuple[str, str, str], None] = {}

    @classmethod
    def from_settings(cls, settings: Mapping) -> "ProlificPlatform":
        ids = settings.get("PROLIFIC_STUDY_IDS") or ()
        if isinstance(ids, str):
            ids = tuple(s.strip() for s in ids.split(",") if s.strip())
        verify = str(settings.get("PROLIFIC_VERIFY_ARRIVAL") or "auto").strip().lower()
        has_token = bool(os.environ.get("PROLIFIC_TOKEN"))
        if verify == "auto":
            # With a token, every arrival is confirmed; one the API cannot confirm right
            # now gets in only where unverified arrivals are allowed.
            allow = str(settings.get("ALLOW_UNVERIFIED_ARRIVALS") or "").lower()
            lenient = "prolific" in [a.strip() for a in allow.split(",")]
            verify = ("check" if lenient else "require") if has_token else "off"
        factory = None
        if verify != "off" and has_token:
            base = str(settings.get("PROLIFIC_API_BASE") or API_BASE)

            def factory() -> ProlificClient:
                # An arrival waits on this: a short timeout and one retry, not the batch defaults.
                return ProlificClient(base_url=base, timeout_s=5.0, max_retries=1, backoff_s=0.2, max_wait_s=2.0)

        return cls(settings.get("PROLIFIC_COMPLETION_CODE") or "", study_ids=tuple(ids), verify=verify,
                   client_factory=factory)

    unverified_risk = ("Anyone who types a participant id (PROLIFIC_PID) into the study URL is taken for that "
                       "participant, and works (and is paid) in their name.")
    verify_hint = "Set PROLIFIC_TOKEN (a Prolific API token) so every arrival is confirmed with Prolific."

    @property
    def verifies_arrivals(self) -> bool:
        return self.verify != "off" and self._client_factory is not None

    def check_arrival(self, arrival: Arrival) -> str:
        """Ask Prolific whether the arrival's session is this participant's, in this study.

        A session Prolific gives to another participant or study (a forged
        ``PROLIFIC_PID``) raises ``PlatformError``. When the API cannot be asked,
        ``check`` lets the participant in (``"unverified"``, logged; ``reconcile``
        compares every session afterwards) and ``require`` turns them away.
        """
        if self.verify == "off" or self._client_factory is None:
            return "unchecked"
        key = (arrival.worker_id or "", arrival.external_assignment_id or "", arrival.external_task_id or "")
        if key in self._verified:
            return "verified"
        try:
            with self._client_factory() as client:
                ok = client.verify_session(arrival)
        except ProlificAPIError as e:
            if e.status == 404:
                ok = False  # no such session on Prolific
            else:
                log.warning("Could not confirm Prolific session %s with the API (%s).", key[1], e)
                if self.verify == "require":
                    msg = ("We could not confirm your Prolific session just now. Please wait a minute and open the "
                           "study again from Prolific.")
                    raise PlatformError(msg) from None
                return "unverified"
        if not ok:
            msg = ("Prolific does not know this session for your participant id and study. Please return to "
                   "Prolific and open the study from there.")
            raise PlatformError(msg)
        if len(self._verified) >= self.VERIFIED_CACHE:
            self._verified.pop(next(iter(self._verified)))
        self._verified[key] = None
        return "verified"

    def arrival(self, args: Mapping[str, str]) -> Arrival:
        pid = check_text_param(args, "PROLIFIC_PID", PROLIFIC_ID_RE, "Prolific participant id")
        study = check_text_param(args, "STUDY_ID", PROLIFIC_ID_RE, "Prolific study id")
        session = check_text_param(args, "SESSION_ID", PROLIFIC_ID_RE, "Prolific session id")
        if self.study_ids and study not in self.study_ids:
            msg = "This Prolific study is not one this site runs. Please return to Prolific and open the study again."
            raise PlatformError(msg)
        return Arrival(
            platform=self.name,
            worker_id=pid,
            preview=False,
            external_assignment_id=session,
            external_task_id=study,
            submit_to=None,
        )

    def completion(self, arrival: Arrival, *, local_assignment_id: str, answer: Mapping[str, str]) -> dict:
        return {"kind": "redirect", "url": f"{COMPLETE_URL}?{urlencode({'cc': self.completion_code})}"}


def study_url_with_placeholders(url: str) -> str:
    """Return ``url`` with the three Prolific placeholders appended as query parameters."""
    parts = urlsplit(url)
    if parts.scheme != "https" or not parts.netloc:
        msg = f"The study URL must be an https:// address Prolific participants can reach, got {url!r}."
        raise PlatformConfigError(msg)
    # The braces and percent signs must reach Prolific literally, so no urlencode here.
    extra = "&".join(f"{k}={v}" for k, v in PLACEHOLDERS.items())
    sep = "&" if parts.query else "?"
    base = url.split("#", 1)[0]
    return f"{base}{sep}{extra}"


class ProlificAPIError(RuntimeError):
    """The Prolific API refused a request, or kept failing after retries."""

    def __init__(self, message: str, *, status: int | None = None):
        super().__init__(message)
        self.status = status


def _retry_after_s(value: str | None, default: float) -> float:
    got = retry_after_s(value)
    return default if got is None else got


class ProlificClient:
    """A small Prolific API client with polite retries.

    429 is always retried after ``Retry-After`` (the request was not carried out).
    5xx and connection errors are retried only for requests that are safe to repeat
    (GET and the idempotent transitions); a create or pay that fails that way raises,
    because repeating it could make a second study or pay a bonus twice.
    The token is read from ``PROLIFIC_TOKEN`` and never logged or shown.
    """

    def __init__(
        self,
        token: str | None = None,
        *,
        base_url: str = API_BASE,
        session: requests.Session | None = None,
        max_retries: int = 4,
        backoff_s: float = 1.0,
        max_wait_s: float = 60.0,
        timeout_s: float = 30.0,
        sleep: Callable[[float], None] = time.sleep,
    ):
        token = token if token is not None else os.environ.get("PROLIFIC_TOKEN", "")
        if not token:
            msg = "No Prolific API token: set PROLIFIC_TOKEN in the environment."
            raise PlatformConfigError(msg)
        self._token = token
        self.base_url = base_url if base_url.endswith("/") else base_url + "/"
        self._session = session or requests.Session()
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.max_wait_s = max_wait_s
        self.timeout_s = timeout_s
        self._sleep = sleep

    def __repr__(self) -> str:
        return f"ProlificClient(base_url={self.base_url!r}, token=<hidden>)"

    def close(self) -> None:
        self._session.close()

    def __enter__(self) -> "ProlificClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- transport ---------------------------------------------------------------------
    def request(self, method: str, path: str, *, params: Mapping | None = None, json_body: Any = None,
                retry_5xx: bool | None = None) -> Any:
        """Send one API request and return the decoded JSON (or None for an empty body)."""
        if path.startswith(("http://", "https://", "/")):
            msg = f"API paths are relative to the base URL, got {path!r}."
            raise ValueError(msg)
        url = self.base_url + path
        if retry_5xx is None:
            retry_5xx = method.upper() == "GET"
        headers = {"Authorization": f"Token {self._token}", "Accept": "application/json"}
        attempt = 0
        while True:
            attempt += 1
            try:
                resp = self._session.request(method, url, params=params, json=json_body, headers=headers,
                                             timeout=self.timeout_s, allow_redirects=False)
            except requests.RequestException as e:
                if retry_5xx and attempt <= self.max_retries:
                    wait = min(self.max_wait_s, self.backoff_s * 2 ** (attempt - 1))
                    log.warning("Prolific %s %s failed (%s); retry %d in %.1f s", method, path, type(e).__name__,
                                attempt, wait)
                    self._sleep(wait)
                    continue
                msg = f"Could not reach the Prolific API for {method} {path} ({type(e).__name__})."
                raise ProlificAPIError(msg) from e
            status = resp.status_code
            if status == 429 and attempt <= self.max_retries:
                backoff = self.backoff_s * 2 ** (attempt - 1)
                wait = min(self.max_wait_s, _retry_after_s(resp.headers.get("Retry-After"), backoff))
                log.warning("Prolific rate limit on %s %s; waiting %.1f s", method, path, wait)
                self._sleep(wait)
                continue
            if 500 <= status < 600 and retry_5xx and attempt <= self.max_retries:
                wait = min(self.max_wait_s, self.backoff_s * 2 ** (attempt - 1))
                log.warning("Prolific %s %s answered %d; retry %d in %.1f s", method, path, status, attempt, wait)
                self._sleep(wait)
                continue
            if status >= 400:
                detail = resp.text[:300]
                msg = f"Prolific {method} {path} answered HTTP {status}: {detail}"
                if 500 <= status and not retry_5xx:
                    msg += " (not retried: the request may have been carried out; check in the Prolific app)"
                raise ProlificAPIError(msg, status=status)
            if not resp.content:
                return None
            try:
                return resp.json()
            except ValueError as e:
                msg = f"Prolific {method} {path} answered with a body that is not JSON."
                raise ProlificAPIError(msg, status=status) from e

    # -- studies -----------------------------------------------------------------------
    def create_study(  # noqa: PLR0913  (keyword-only: one per field of Prolific's study object)
        self,
        *,
        name: str,
        description: str,
        study_url: str,
        completion_code: str,
        reward_cents: int,
        estimated_minutes: int,
        total_places: int,
        internal_name: str | None = None,
        min_hourly_cents: int = 800,
        extra: Mapping[str, Any] | None = None,
    ) -> dict:
        """Create a draft study (UNPUBLISHED) and return Prolific's study object.

        ``reward_cents`` is per participant in the account's currency; the rate must be at
        least ``min_hourly_cents`` per hour (Prolific's minimum is about 8 $/h; the paper paid 10 $/h).
        """
        problems = []
        if not COMPLETION_CODE_RE.fullmatch(completion_code or ""):
            problems.append(f"completion_code must be 4-32 letters or digits, got {completion_code!r}")
        if not isinstance(reward_cents, int) or reward_cents <= 0:
            problems.append(f"reward_cents must be a positive whole number of cents, got {reward_cents!r}")
        if not isinstance(estimated_minutes, int) or estimated_minutes <= 0:
            problems.append(f"estimated_minutes must be a positive whole number, got {estimated_minutes!r}")
        if not isinstance(total_places, int) or total_places <= 0:
            problems.append(f"total_places must be a positive whole number, got {total_places!r}")
        if not problems and reward_cents * 60 < min_hourly_cents * estimated_minutes:
            rate = reward_cents * 60 / estimated_minutes
            problems.append(f"the reward pays {rate:.0f} cents/h, below the minimum {min_hourly_cents} cents/h")
        if problems:
            msg = "Cannot create the Prolific study: " + "; ".join(problems) + "."
            raise PlatformConfigError(msg)
        body = {
            "name": name,
            "internal_name": internal_name or name,
            "description": description,
            "external_study_url": study_url_with_placeholders(study_url),
            "prolific_id_option": "url_parameters",
            "completion_codes": [
                {"code": completion_code, "code_type": "COMPLETED", "actions": [{"action": "MANUALLY_REVIEW"}]}
            ],
            "reward": reward_cents,
            "estimated_completion_time": estimated_minutes,
            "total_available_places": total_places,
            "device_compatibility": ["desktop"],
        }
        body.update(extra or {})
        study = self.request("POST", "studies/", json_body=body, retry_5xx=False)
        log.info("Created Prolific draft study %s (%d places)", study.get("id"), total_places)
        return study

    def publish_study(self, study_id: str) -> dict:
        _check_id(study_id, "study id")
        return self.request("POST", f"studies/{study_id}/transition/", json_body={"action": "PUBLISH"}, retry_5xx=True)

    # -- submissions -------------------------------------------------------------------
    def iter_submissions(self, study_id: str, *, page_size: int = 100, status: str | None = None) -> Iterator[dict]:
        """Yield every submission of a study, page by page."""
        _check_id(study_id, "study id")
        page = 1
        while True:
            params = {"study": study_id, "page": page, "page_size": page_size}
            if status:
                params["status"] = status
            data = self.request("GET", "submissions/", params=params) or {}
            results = data.get("results", []) if isinstance(data, dict) else list(data)
            yield from results
            if isinstance(data, dict) and "_links" in data:
                nxt = (data.get("_links") or {}).get("next") or {}
                has_next = bool(nxt.get("href")) if isinstance(nxt, dict) else False
            else:
                has_next = len(results) >= page_size
            # A next link is only a hint: the token is never sent to a URL the server hands us.
            if not results or not has_next:
                return
            page += 1

    def list_submissions(self, study_id: str, **kw) -> list[dict]:
        return list(self.iter_submissions(study_id, **kw))

    def get_submission(self, submission_id: str) -> dict:
        _check_id(submission_id, "submission id")
        return self.request("GET", f"submissions/{submission_id}/")

    def verify_session(self, arrival: Arrival) -> bool:
        """Return True when Prolific confirms the arrival's session belongs to its participant and study."""
        sub = self.get_submission(arrival.external_assignment_id or "")
        return sub.get("participant") == arrival.worker_id and sub.get("study_id") == arrival.external_task_id

    def reconcile(self, study_id: str, local: Mapping[str, str]) -> dict[str, list[str]]:
        """Compare local answers (session id -> participant id) with the study's submissions on Prolific.

        Returns session ids by outcome: ``matched``; ``participant_mismatch`` (the local record
        names another participant than Prolific: a forged PROLIFIC_PID); ``not_on_prolific``
        (no such submission in the study); ``not_local`` (Prolific has a completed submission
        the database has no answer for: lost, or the worker never reached the completion).
        """
        remote = {sub.get("id"): sub for sub in self.iter_submissions(study_id)}
        out: dict[str, list[str]] = {"matched": [], "participant_mismatch": [], "not_on_prolific": [], "not_local": []}
        for sid, pid in sorted(local.items()):
            sub = remote.get(sid)
            if sub is None:
                out["not_on_prolific"].append(sid)
            elif sub.get("participant") != pid:
                out["participant_mismatch"].append(sid)
            else:
                out["matched"].append(sid)
        done = {"AWAITING REVIEW", "AWAITING_REVIEW", "APPROVED", "REJECTED"}
        out["not_local"] = sorted(sid for sid, sub in remote.items() if sid not in local and sub.get("status") in done)
        return out

    def approve(self, submission_id: str) -> dict:
        _check_id(submission_id, "submission id")
        return self.request("POST", f"submissions/{submission_id}/transition/", json_body={"action": "APPROVE"},
                            retry_5xx=True)

    def reject(self, submission_id: str, *, message: str, rejection_category: str) -> dict:
        """Reject a submission; Prolific requires a message of 100+ characters and a category."""
        _check_id(submission_id, "submission id")
        problems = []
        if not isinstance(message, str) or len(message.strip()) < MIN_REJECT_MESSAGE:
            problems.append(f"the message must be at least {MIN_REJECT_MESSAGE} characters "
                            f"(it was {len((message or '').strip())})")
        if rejection_category not in REJECTION_CATEGORIES:
            problems.append(f"rejection_category {rejection_category!r} is not one of "
                            f"{', '.join(sorted(REJECTION_CATEGORIES))}")
        if problems:
            msg = "Cannot reject the Prolific submission: " + "; ".join(problems) + "."
            raise PlatformConfigError(msg)
        body = {"action": "REJECT", "message": message.strip(), "rejection_category": rejection_category}
        return self.request("POST", f"submissions/{submission_id}/transition/", json_body=body, retry_5xx=True)

    # -- bonuses -----------------------------------------------------------------------
    def create_bonuses(self, study_id: str, bonuses_cents: Mapping[str, int]) -> dict:
        """Set up (not pay) a bulk bonus; returns Prolific's object, whose ``id`` the pay call needs."""
        _check_id(study_id, "study id")
        lines = []
        for pid, cents in sorted(bonuses_cents.items()):
            _check_id(pid, "participant id")
            if not isinstance(cents, int) or cents <= 0:
                msg = f"Bonus for {pid} must be a positive whole number of cents, got {cents!r}."
                raise PlatformConfigError(msg)
            lines.append(f"{pid},{cents // 100}.{cents % 100:02d}")
        if not lines:
            msg = "No bonuses to set up."
            raise PlatformConfigError(msg)
        body = {"study_id": study_id, "csv_bonuses": "\n".join(lines) + "\n"}
        return self.request("POST", "submissions/bonus-payments/", json_body=body, retry_5xx=False)

    def pay_bonuses(self, bulk_id: str) -> Any:
        """Pay a set-up bulk bonus. Not idempotent: prefer ``pay_bonuses_once``."""
        if not re.fullmatch(r"[0-9A-Za-z]{8,64}", bulk_id or ""):
            msg = f"Bulk bonus id {bulk_id!r} is not valid."
            raise PlatformConfigError(msg)
        return self.request("POST", f"bulk-bonus-payments/{bulk_id}/pay/", retry_5xx=False)

    def pay_bonuses_once(self, study_id: str, bonuses_cents: Mapping[str, int], *, key: str,
                         ledger: str | os.PathLike) -> dict:
        """Set up and pay a bulk bonus at most once per ``key``, recording each step in ``ledger``.

        A rerun after a crash or an error resumes: a set-up that exists is not made again,
        a bonus that was paid is not paid again. A pay request whose outcome is unknown
        (the server failed mid-request) is never resent: it raises, asking a person to look.
        """
        path = Path(ledger)
        book = json.loads(path.read_text()) if path.exists() else {}
        entry = book.get(key)
        want = {k: int(v) for k, v in sorted(bonuses_cents.items())}
        if entry and entry.get("bonuses") != want:
            msg = f"Bonus key {key!r} was already used for different amounts; choose a new key."
            raise PlatformConfigError(msg)
        if entry and entry.get("state") == "paid":
            return entry
        if entry and entry.get("state") == "paying":
            msg = (
                f"The pay request for bonus {key!r} (bulk id {entry.get('bulk_id')}) was sent but its outcome is "
                "unknown; "
                "check it in the Prolific app, then mark it in the ledger. It was not sent again."
            )
            raise ProlificAPIError(msg)
        if not entry:
            created = self.create_bonuses(study_id, want)
            entry = {"study_id": study_id, "bonuses": want, "bulk_id": created.get("id"), "state": "created"}
            book[key] = entry
            _write_ledger(path, book)
        entry["state"] = "paying"
        _write_ledger(path, book)
        try:
            self.pay_bonuses(entry["bulk_id"])
        except ProlificAPIError as e:
            if e.status is not None and 400 <= e.status < 500:
                entry["state"] = "created"  # refused outright, so nothing was paid
                _write_ledger(path, book)
            raise
        entry["state"] = "paid"
        _write_ledger(path, book)
        log.info("Paid Prolific bonus %s to %d participants", key, len(want))
        return entry


def _write_ledger(path: Path, book: dict) -> None:
    write_json(path, book)


def _check_id(value: str, what: str) -> None:
    if not isinstance(value, str) or not PROLIFIC_ID_RE.fullmatch(value):
        msg = f"{value!r} is not a valid Prolific {what} (24 hexadecimal characters)."
        raise PlatformConfigError(msg)
