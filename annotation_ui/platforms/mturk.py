"""Amazon Mechanical Turk ExternalQuestion: arrival, completion, and boto3 publishing.

Facts (MTurk Requester API reference):
- The HIT's ``ExternalURL`` (HTTPS) is shown in an iframe, with ``assignmentId``, ``hitId``,
  ``workerId`` and ``turkSubmitTo`` appended. Preview sends
  ``assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE`` and no ``workerId``.
- The answer form POSTs to ``<turkSubmitTo>/mturk/externalSubmit`` and must carry ``assignmentId``.
- Production is https://www.mturk.com, the sandbox https://workersandbox.mturk.com; the
  requester API is ``mturk-requester(-sandbox).us-east-1.amazonaws.com``.
- ``UniqueRequestToken`` (at most 64 characters, remembered for 24 hours) makes a retried
  ``SendBonus`` or ``CreateHIT`` a no-op: the repeat fails with an error naming the earlier request.

MTurk stopped taking new customers on 30 July 2026; existing requester accounts still work.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
from decimal import Decimal, InvalidOperation
from typing import Any, Callable, Iterator, Mapping
from urllib.parse import urlsplit
from xml.sax.saxutils import escape

from .base import Arrival, CrowdPlatform, PlatformConfigError, PlatformError, check_text_param

log = logging.getLogger(__name__)

PREVIEW_ASSIGNMENT_ID = "ASSIGNMENT_ID_NOT_AVAILABLE"
PRODUCTION_WORKER_HOST = "https://www.mturk.com"
SANDBOX_WORKER_HOST = "https://workersandbox.mturk.com"
SUBMIT_HOSTS = (PRODUCTION_WORKER_HOST, SANDBOX_WORKER_HOST)
# The production worker site that frames an ExternalQuestion moved to worker.mturk.com;
# the legacy www.mturk.com pages still frame it, and the sandbox frames from its own host.
PRODUCTION_FRAME_HOSTS = (PRODUCTION_WORKER_HOST, "https://worker.mturk.com")
SUBMIT_PATH = "/mturk/externalSubmit"
SANDBOX_ENDPOINT = "https://mturk-requester-sandbox.us-east-1.amazonaws.com"
PRODUCTION_ENDPOINT = "https://mturk-requester.us-east-1.amazonaws.com"
EXTERNAL_QUESTION_NS = "http://mechanicalturk.amazonaws.com/AWSMechanicalTurkDataSchemas/2006-07-14/ExternalQuestion.xsd"
# MTurk ids are upper-case letters and digits (assignment and HIT ids about 30, worker ids 12-14).
MTURK_ID_RE = re.compile(r"[A-Z0-9]{8,64}")
ANSWER_KEY_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")


def check_submit_to(value: str | None, allowed: tuple[str, ...] = SUBMIT_HOSTS) -> str:
    """Return the canonical ``turkSubmitTo`` origin when it is an allowed MTurk host; else raise."""
    bad = "This task was opened from an address that is not Mechanical Turk. Please open it from MTurk."
    if not value or not isinstance(value, str) or len(value) > 200:
        raise PlatformError(bad)
    parts = urlsplit(value)
    if parts.username or parts.password or parts.query or parts.fragment or parts.path not in ("", "/"):
        raise PlatformError(bad)
    origin = f"{parts.scheme}://{parts.netloc}".lower()
    if origin not in allowed:
        raise PlatformError(bad)
    return origin


class MTurkPlatform(CrowdPlatform):
    """Workers who arrive in an MTurk ExternalQuestion frame."""

    name = "mturk"
    frame_ancestors = PRODUCTION_FRAME_HOSTS + (SANDBOX_WORKER_HOST,)
    form_targets = SUBMIT_HOSTS

    unverified_risk = ("Anyone who types an assignmentId, hitId and workerId into the task URL is taken for that "
                       "worker, and works in their name.")
    verify_hint = ("Give the app requester credentials (AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, or AWS_PROFILE, "
                   "or MTURK_VERIFY_ARRIVAL=on with another boto3 credential source) so each arrival's HIT is "
                   "checked with MTurk.")
    #: How many confirmed (worker, assignment, HIT) triples each process remembers.
    VERIFIED_CACHE = 4096

    def __init__(self, *, submit_hosts: tuple[str, ...] = SUBMIT_HOSTS,
                 requester_factory: "Callable[[], MTurkRequester] | None" = None):
        self._requester_factory = requester_factory
        self._requester: MTurkRequester | None = None
        self._verified: dict[tuple[str, str, str], str] = {}
        for h in submit_hosts:
            if h not in SUBMIT_HOSTS:
                msg = f"MTURK_SUBMIT_HOSTS may only hold {', '.join(SUBMIT_HOSTS)}; got {h!r}."
                raise PlatformConfigError(msg)
        self.submit_hosts = tuple(submit_hosts)
        self.form_targets = self.submit_hosts
        frames = PRODUCTION_FRAME_HOSTS if PRODUCTION_WORKER_HOST in submit_hosts else ()
        self.frame_ancestors = frames + ((SANDBOX_WORKER_HOST,) if SANDBOX_WORKER_HOST in submit_hosts else ())

    @classmethod
    def from_settings(cls, settings: Mapping) -> "MTurkPlatform":
        hosts = settings.get("MTURK_SUBMIT_HOSTS") or SUBMIT_HOSTS
        if isinstance(hosts, str):
            hosts = tuple(h.strip() for h in hosts.split(",") if h.strip())
        verify = str(settings.get("MTURK_VERIFY_ARRIVAL") or "auto").strip().lower()
        if verify not in ("auto", "on", "off"):
            msg = f"MTURK_VERIFY_ARRIVAL must be one of auto, on, off; got {verify!r}."
            raise PlatformConfigError(msg)
        if verify == "auto":
            verify = "on" if (os.environ.get("AWS_ACCESS_KEY_ID") or os.environ.get("AWS_PROFILE")) else "off"
        factory = None
        if verify == "on":
            production = str(settings.get("MTURK_PRODUCTION") or "").strip().lower() in ("1", "true", "yes", "on")

            def factory() -> MTurkRequester:
                # An arrival waits on this: short timeouts, one retry.
                from botocore.config import Config

                cfg = Config(connect_timeout=3, read_timeout=5, retries={"max_attempts": 2, "mode": "standard"})
                return MTurkRequester(production=production, config=cfg)

        return cls(submit_hosts=tuple(hosts), requester_factory=factory)

    @property
    def verifies_arrivals(self) -> bool:
        return self._requester_factory is not None

    def check_arrival(self, arrival: Arrival) -> str:
        """Ask MTurk whether the arrival's HIT is this requester's, and its assignment this worker's.

        MTurk's ``GetAssignment`` answers only for an assignment that was submitted
        (Submitted, Approved or Rejected); while a worker is still on the task it
        knows the HIT alone (``GetHIT``). So: a HIT that is not this requester's, or
        an assignment MTurk gives to another worker or HIT, is turned away; a live
        HIT with an assignment not yet submitted is ``"hit-verified"``, and
        ``reconcile`` checks the assignment once it is submitted. When MTurk cannot
        be asked, the arrival is turned away.
        """
        if self._requester_factory is None:
            return "unchecked"
        key = (arrival.worker_id or "", arrival.external_assignment_id or "", arrival.external_task_id or "")
        if key in self._verified:
            return self._verified[key]
        from botocore.exceptions import BotoCoreError, ClientError

        retry = "We could not confirm this HIT with Mechanical Turk just now. Please wait a minute and open it again."
        try:
            if self._requester is None:
                self._requester = self._requester_factory()
            client = self._requester.client
            client.get_hit(HITId=arrival.external_task_id)
        except ClientError as e:
            if _retryable(e):
                log.warning("Could not confirm MTurk HIT %s (%s).", arrival.external_task_id,
                            e.response.get("Error", {}).get("Code"))
                raise PlatformError(retry) from None
            msg = "This HIT is not one this site published. Please open the task from Mechanical Turk."
            raise PlatformError(msg) from None
        except BotoCoreError as e:
            log.warning("Could not confirm MTurk HIT %s: %s", arrival.external_task_id, e)
            raise PlatformError(retry) from None
        status = "hit-verified"
        try:
            a = client.get_assignment(AssignmentId=arrival.external_assignment_id).get("Assignment") or {}
        except ClientError as e:
            if _retryable(e):
                log.warning("Could not look up MTurk assignment %s (%s).", arrival.external_assignment_id,
                            e.response.get("Error", {}).get("Code"))
            a = None  # not submitted yet (MTurk knows only submitted assignments), or unknown
        except BotoCoreError as e:
            log.warning("Could not look up MTurk assignment %s: %s", arrival.external_assignment_id, e)
            a = None
        if a:
            if a.get("WorkerId") != arrival.worker_id or a.get("HITId") != arrival.external_task_id:
                msg = ("Mechanical Turk gives this assignment to another worker or HIT. Please open the task from "
                       "Mechanical Turk.")
                raise PlatformError(msg)
            status = "verified"
        if len(self._verified) >= self.VERIFIED_CACHE:
            self._verified.pop(next(iter(self._verified)))
        self._verified[key] = status
        return status

    def arrival(self, args: Mapping[str, str]) -> Arrival:
        assignment = args.get("assignmentId")
        hit = check_text_param(args, "hitId", MTURK_ID_RE, "HIT id")
        if assignment == PREVIEW_ASSIGNMENT_ID:
            # Preview: anyone can see it, nobody is identified, nothing may be written.
            return Arrival(platform=self.name, worker_id=None, preview=True,
                           external_assignment_id=None, external_task_id=hit, submit_to=None)
        assignment = check_text_param(args, "assignmentId", MTURK_ID_RE, "assignment id")
        worker = check_text_param(args, "workerId", MTURK_ID_RE, "worker id")
        submit_to = check_submit_to(args.get("turkSubmitTo"), self.submit_hosts)
        return Arrival(platform=self.name, worker_id=worker, preview=False,
                       external_assignment_id=assignment, external_task_id=hit, submit_to=submit_to)

    def completion(self, arrival: Arrival, *, local_assignment_id: str, answer: Mapping[str, str]) -> dict:
        if arrival.preview or not arrival.external_assignment_id:
            msg = "This is a preview. Please accept the HIT on Mechanical Turk before submitting."
            raise PlatformError(msg)
        submit_to = check_submit_to(arrival.submit_to, self.submit_hosts)
        fields = {}
        for k, v in answer.items():
            if not ANSWER_KEY_RE.fullmatch(k) or k == "assignmentId":
                msg = f"Answer field name {k!r} cannot be sent to MTurk."
                raise PlatformError(msg)
            fields[k] = str(v)
        fields["local_assignment_id"] = local_assignment_id
        fields["assignmentId"] = arrival.external_assignment_id
        return {"kind": "post", "url": submit_to + SUBMIT_PATH, "fields": fields}


# -- publishing (requester side) -------------------------------------------------------
def external_question_xml(url: str, *, frame_height: int = 0) -> str:
    """Return the ExternalQuestion XML for ``url`` (HTTPS); ``frame_height`` 0 = the whole window."""
    parts = urlsplit(url)
    if parts.scheme != "https" or not parts.netloc:
        msg = f"MTurk needs an https:// ExternalURL, got {url!r}."
        raise PlatformConfigError(msg)
    if not isinstance(frame_height, int) or not 0 <= frame_height <= 4000:
        msg = f"frame_height must be 0-4000 pixels, got {frame_height!r}."
        raise PlatformConfigError(msg)
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<ExternalQuestion xmlns="{EXTERNAL_QUESTION_NS}">'
        f"<ExternalURL>{escape(url)}</ExternalURL>"
        f"<FrameHeight>{frame_height}</FrameHeight>"
        "</ExternalQuestion>"
    )


def usd(amount: str | Decimal | int | float) -> str:
    """Return a US-dollar amount as MTurk wants it ("0.50"); reject what is not positive cents."""
    try:
        d = Decimal(str(amount))
    except InvalidOperation as e:
        msg = f"{amount!r} is not a dollar amount."
        raise PlatformConfigError(msg) from e
    if d <= 0 or d != d.quantize(Decimal("0.01")):
        msg = f"Dollar amounts must be positive whole cents, got {amount!r}."
        raise PlatformConfigError(msg)
    return f"{d:.2f}"


def bonus_token(assignment_id: str, reason: str) -> str:
    """Return the deterministic UniqueRequestToken of a bonus: sha256 of assignment and reason (64 hex)."""
    return hashlib.sha256(f"bonus\n{assignment_id}\n{reason}".encode("utf-8")).hexdigest()


def _already_done(err: Exception) -> bool:
    """Return True when a ClientError says the UniqueRequestToken was already used."""
    resp = getattr(err, "response", None) or {}
    message = str(resp.get("Error", {}).get("Message", ""))
    return "UniqueRequestToken" in message or "already been processed" in message


def _retryable(err: Exception) -> bool:
    """Return True for failures a retry can fix: throttling, MTurk's ServiceFault, 5xx, network."""
    resp = getattr(err, "response", None)
    if resp is None:
        return True  # BotoCoreError: connection reset, timeout
    code = str(resp.get("Error", {}).get("Code", ""))
    status = int(resp.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0)
    return status >= 500 or code in {"ServiceFault", "ServiceUnavailable", "Throttling", "ThrottlingException",
                                     "RequestLimitExceeded"}


class MTurkRequester:
    """Requester-side MTurk calls over a boto3 ``mturk`` client.

    The sandbox is the default; ``production=True`` is the only way to spend money.
    """

    def __init__(self, client: Any = None, *, production: bool = False, region: str = "us-east-1", **client_kw):
        self.production = bool(production)
        self.endpoint = PRODUCTION_ENDPOINT if self.production else SANDBOX_ENDPOINT
        if client is None:
            import boto3

            client = boto3.client("mturk", region_name=region, endpoint_url=self.endpoint, **client_kw)
        else:
            actual = getattr(getattr(client, "meta", None), "endpoint_url", None)
            if actual and actual.rstrip("/") != self.endpoint:
                msg = (
                    f"The MTurk client points at {actual!r} but this requester is set for "
                    f"{'production' if self.production else 'the sandbox'} ({self.endpoint}); "
                    "pass production=True to use production."
                )
                raise PlatformConfigError(msg)
        self.client = client
        self.worker_host = PRODUCTION_WORKER_HOST if self.production else SANDBOX_WORKER_HOST

    def create_hit_type(self, *, title: str, description: str, reward_usd, duration_s: int,
                        auto_approval_delay_s: int = 3 * 24 * 3600, keywords: str = "",
                        qualification_requirements: list[dict] | None = None) -> str:
        kw = dict(Title=title, Description=description, Reward=usd(reward_usd),
                  AssignmentDurationInSeconds=int(duration_s), AutoApprovalDelayInSeconds=int(auto_approval_delay_s))
        if keywords:
            kw["Keywords"] = keywords
        if qualification_requirements:
            kw["QualificationRequirements"] = qualification_requirements
        return self.client.create_hit_type(**kw)["HITTypeId"]

    def create_hit(self, hit_type_id: str, url: str, *, max_assignments: int, lifetime_s: int,
                   frame_height: int = 0, annotation: str | None = None, unique_key: str | None = None) -> dict:
        """Create a HIT of ``hit_type_id`` showing ``url``; ``unique_key`` makes a retry idempotent."""
        kw = dict(HITTypeId=hit_type_id, MaxAssignments=int(max_assignments), LifetimeInSeconds=int(lifetime_s),
                  Question=external_question_xml(url, frame_height=frame_height))
        if annotation:
            kw["RequesterAnnotation"] = annotation[:255]
        if unique_key:
            kw["UniqueRequestToken"] = hashlib.sha256(f"hit\n{unique_key}".encode()).hexdigest()
        return self.client.create_hit_with_hit_type(**kw)["HIT"]

    def create_qualification_type(self, *, name: str, description: str, keywords: str = "",
                                  test_xml: str | None = None, answer_key_xml: str | None = None,
                                  test_duration_s: int | None = None, retry_delay_s: int | None = None,
                                  auto_granted: bool = False) -> str:
        kw: dict[str, Any] = dict(Name=name, Description=description, QualificationTypeStatus="Active")
        if keywords:
            kw["Keywords"] = keywords
        if test_xml:
            kw["Test"] = test_xml
            kw["TestDurationInSeconds"] = int(test_duration_s or 600)
        if answer_key_xml:
            kw["AnswerKey"] = answer_key_xml
        if retry_delay_s is not None:
            kw["RetryDelayInSeconds"] = int(retry_delay_s)
        if auto_granted:
            kw["AutoGranted"] = True
        return self.client.create_qualification_type(**kw)["QualificationType"]["QualificationTypeId"]

    def iter_assignments(self, hit_id: str, *, statuses: tuple[str, ...] = ("Submitted", "Approved", "Rejected"),
                         page_size: int = 100) -> Iterator[dict]:
        """Yield every assignment of a HIT, following ``NextToken`` page by page."""
        token = None
        while True:
            kw = dict(HITId=hit_id, MaxResults=page_size, AssignmentStatuses=list(statuses))
            if token:
                kw["NextToken"] = token
            page = self.client.list_assignments_for_hit(**kw)
            yield from page.get("Assignments", [])
            token = page.get("NextToken")
            if not token or not page.get("Assignments"):
                return

    def sync_assignments(self, hit_ids: list[str], **kw) -> list[dict]:
        """Return the assignments of every HIT (for reconciling the local database after a restart)."""
        out = []
        for hit in hit_ids:
            out.extend(self.iter_assignments(hit, **kw))
        log.info("Synced %s MTurk assignments from %s HITs", f"{len(out):,}", f"{len(hit_ids):,}")
        return out

    def reconcile(self, hit_ids: list[str], local: Mapping[str, str]) -> dict[str, list[str]]:
        """Compare local answers (MTurk assignment id -> worker id) with MTurk's assignments.

        Returns assignment ids by outcome: ``matched``; ``worker_mismatch`` (the local record
        names another worker than MTurk: a forged ``workerId``); ``not_on_mturk`` (MTurk has no
        such submitted assignment: forged, or the worker never submitted the MTurk form);
        ``not_local`` (submitted on MTurk, no local answer: lost). Run it after a restart.
        """
        remote = {a["AssignmentId"]: a for a in self.sync_assignments(hit_ids)}
        out: dict[str, list[str]] = {"matched": [], "worker_mismatch": [], "not_on_mturk": [], "not_local": []}
        for aid, wid in sorted(local.items()):
            a = remote.get(aid)
            if a is None:
                out["not_on_mturk"].append(aid)
            elif a.get("WorkerId") != wid:
                out["worker_mismatch"].append(aid)
            else:
                out["matched"].append(aid)
        out["not_local"] = sorted(aid for aid in remote if aid not in local)
        return out

    def approve(self, assignment_id: str, *, feedback: str | None = None) -> None:
        kw = dict(AssignmentId=assignment_id)
        if feedback:
            kw["RequesterFeedback"] = feedback[:1024]
        self.client.approve_assignment(**kw)

    def reject(self, assignment_id: str, *, feedback: str) -> None:
        """Reject with written feedback (MTurk requires it, at most 1024 characters)."""
        if not isinstance(feedback, str) or not feedback.strip():
            msg = "Rejecting an MTurk assignment needs written feedback for the worker."
            raise PlatformConfigError(msg)
        if len(feedback) > 1024:
            msg = f"MTurk feedback is at most 1,024 characters; this one has {len(feedback):,}."
            raise PlatformConfigError(msg)
        self.client.reject_assignment(AssignmentId=assignment_id, RequesterFeedback=feedback.strip())

    def send_bonus(self, *, worker_id: str, assignment_id: str, amount_usd, reason: str) -> str:
        """Pay a bonus once: the token is derived from assignment and reason, so a retry never pays twice.

        Returns ``"sent"``, or ``"already-sent"`` when MTurk says the token was used before.
        """
        if not reason or not reason.strip():
            msg = "A bonus needs a reason the worker can read."
            raise PlatformConfigError(msg)
        from botocore.exceptions import ClientError

        token = bonus_token(assignment_id, reason)
        try:
            self.client.send_bonus(WorkerId=worker_id, BonusAmount=usd(amount_usd), AssignmentId=assignment_id,
                                   Reason=reason, UniqueRequestToken=token)
        except ClientError as e:
            if _already_done(e):
                log.info("Bonus for %s was already sent (token %s...)", assignment_id, token[:12])
                return "already-sent"
            raise
        return "sent"

    def send_bonuses(self, bonuses: list[dict], *, retries: int = 2) -> dict[str, str]:
        """Send many bonuses (dicts with worker_id, assignment_id, amount_usd, reason), retrying failures.

        Safe to rerun whole after a crash: each bonus carries its deterministic token.
        Returns assignment id -> "sent" / "already-sent" / "failed: <error>".
        """
        from botocore.exceptions import BotoCoreError, ClientError

        out: dict[str, str] = {}
        for b in bonuses:
            for attempt in range(retries + 1):
                try:
                    out[b["assignment_id"]] = self.send_bonus(**b)
                    break
                except (ClientError, BotoCoreError) as e:
                    code = getattr(e, "response", {}).get("Error", {}).get("Code", type(e).__name__)
                    out[b["assignment_id"]] = f"failed: {code}"
                    log.warning("Bonus for %s failed (attempt %d): %s", b["assignment_id"], attempt + 1, code)
                    if not _retryable(e):
                        break
        return out
