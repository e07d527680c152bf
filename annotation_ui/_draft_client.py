"""A client for any OpenAI-compatible ``/v1/chat/completions`` endpoint (OpenAI, vLLM, Ollama, a local server).

``ChatClient.complete`` posts one request and returns the parsed ``Completion``.
It retries connection errors, timeouts, 429 and 5xx answers with exponential
backoff, waiting what a ``Retry-After`` header asks for (seconds or an HTTP
date, capped). Other answers (400, 401, 404, ...) and a retried failure that
never recovers raise ``EndpointError``: they say nothing about the route, so
the caller stops instead of recording them as failed drafts.

The API key is sent as ``Authorization: Bearer ...`` and kept only in the
session's headers: it is never logged, stored or put in an error message.
"""

from __future__ import annotations

import datetime as dt
import logging
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

import requests

from core.retry import retry_after_s as core_retry_after_s

log = logging.getLogger(__name__)

RETRY_STATUS = frozenset({429, 500, 502, 503, 504})
#: The longest wait a ``Retry-After`` may ask for (seconds); longer ones are cut to this.
MAX_RETRY_AFTER_S = 120.0


class EndpointError(RuntimeError):
    """The endpoint could not be used (refused, unreachable, an unexpected answer); the message says what to do."""

    def __init__(self, message: str, *, status: int | None = None):
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class Completion:
    """What one chat completion returned (the documented fields the drafter uses)."""

    id: str | None
    content: object
    finish_reason: str | None
    refusal: object
    prompt_tokens: int
    completion_tokens: int


def completions_url(endpoint: str) -> str:
    """``endpoint`` as the chat-completions URL: ``.../v1`` gets ``/chat/completions``; a full URL stays.

    Raises ``ValueError`` for anything that is not an http(s) URL with a host.
    """
    u = urlsplit(endpoint.strip())
    if u.scheme not in ("http", "https") or not u.netloc:
        msg = (f"--endpoint {endpoint!r} is not an http(s) URL; give the server's OpenAI-compatible base URL, "
               "e.g. https://api.openai.com/v1 or http://127.0.0.1:8000/v1.")
        raise ValueError(msg)
    if u.query or u.fragment:
        raise ValueError("--endpoint must not carry a query or fragment (put the key in --api-key-env).")
    path = u.path.rstrip("/")
    if not path.endswith("/chat/completions"):
        path += "/chat/completions"
    return f"{u.scheme}://{u.netloc}{path}"


def retry_after_s(value: str | None, *, now: dt.datetime | None = None) -> float | None:
    """The wait a ``Retry-After`` header asks for (``core.retry``), cut to ``MAX_RETRY_AFTER_S``; None when absent."""
    wait = core_retry_after_s(value, now=now)
    return None if wait is None else min(wait, MAX_RETRY_AFTER_S)


def _int(x) -> int:
    return int(x) if isinstance(x, int) and not isinstance(x, bool) and x >= 0 else 0


def parse_completion(body: object) -> Completion:
    """Read the documented response shape (``id``, ``choices[0].message``, ``finish_reason``, ``usage``)."""
    if not isinstance(body, dict) or not isinstance(body.get("choices"), list) or not body["choices"]:
        raise EndpointError("the endpoint's answer is not a chat completion (no choices); is --endpoint the "
                            "server's OpenAI-compatible /v1 URL?")
    choice = body["choices"][0] if isinstance(body["choices"][0], dict) else {}
    msg = choice.get("message") if isinstance(choice.get("message"), dict) else {}
    usage = body.get("usage") if isinstance(body.get("usage"), dict) else {}
    rid = body.get("id")
    return Completion(id=str(rid)[:200] if rid is not None else None, content=msg.get("content"),
                      finish_reason=str(choice.get("finish_reason"))[:32] if choice.get("finish_reason") else None,
                      refusal=msg.get("refusal"), prompt_tokens=_int(usage.get("prompt_tokens")),
                      completion_tokens=_int(usage.get("completion_tokens")))


class ChatClient:
    """Post chat completions to one endpoint, with retries (see the module's docstring)."""

    def __init__(self, endpoint: str, *, api_key: str | None = None, timeout_s: float = 120.0, retries: int = 5,
                 backoff_s: float = 1.0, max_backoff_s: float = 30.0, sleep=time.sleep):
        self.url = completions_url(endpoint)
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.backoff_s = float(backoff_s)
        self.max_backoff_s = float(max_backoff_s)
        self.sleep = sleep
        self.json_mode = True
        self.session = requests.Session()
        self.session.headers["Content-Type"] = "application/json"
        if api_key:
            self.session.headers["Authorization"] = f"Bearer {api_key}"
        self.retried = 0

    def close(self) -> None:
        self.session.close()

    def _wait(self, attempt: int, retry_after: float | None) -> None:
        wait = retry_after if retry_after is not None else min(self.max_backoff_s, self.backoff_s * 2 ** attempt)
        self.retried += 1
        self.sleep(wait)

    def _post(self, body: dict) -> requests.Response:
        """POST with retries; return the first answer that is not retried."""
        last = None
        for attempt in range(self.retries + 1):
            try:
                r = self.session.post(self.url, json=body, timeout=self.timeout_s)
            except (requests.ConnectionError, requests.Timeout) as e:
                last = f"{type(e).__name__}"
                if attempt < self.retries:
                    self._wait(attempt, None)
                    continue
                raise EndpointError(f"could not reach {self.url} after {self.retries + 1} tries ({last}); check "
                                    "--endpoint and that the server runs, then run the command again (it resumes).")
            if r.status_code in RETRY_STATUS and attempt < self.retries:
                log.info("chat completion answered %s; retrying", r.status_code)
                self._wait(attempt, retry_after_s(r.headers.get("Retry-After")))
                continue
            return r
        raise EndpointError(f"{self.url} kept failing ({last})")  # not reached: the loop returns or raises

    def complete(self, *, model: str, messages: list, max_tokens: int = 1200, temperature: float = 0.2) -> Completion:
        body = {"model": model, "messages": messages, "max_tokens": max_tokens, "temperature": temperature}
        if self.json_mode:
            body["response_format"] = {"type": "json_object"}
        r = self._post(body)
        if r.status_code == 400 and self.json_mode and "response_format" in r.text:
            # A server without JSON mode: ask once more without it (the reply is still checked strictly).
            self.json_mode = False
            body.pop("response_format")
            r = self._post(body)
        if r.status_code in (401, 403):
            raise EndpointError(f"{self.url} refused the request ({r.status_code}): the API key is missing or not "
                                "accepted; set the variable --api-key-env names.", status=r.status_code)
        if r.status_code in RETRY_STATUS:
            raise EndpointError(f"{self.url} still answered {r.status_code} after {self.retries} retries; try again "
                                "later (the command resumes where it stopped).", status=r.status_code)
        if r.status_code != 200:
            raise EndpointError(f"{self.url} answered {r.status_code}: {r.text[:200]!r}; check --endpoint and "
                                "--model.", status=r.status_code)
        try:
            data = r.json()
        except ValueError:
            raise EndpointError(f"{self.url} answered 200 with a body that is not JSON; is --endpoint an "
                                "OpenAI-compatible server?") from None
        return parse_completion(data)
