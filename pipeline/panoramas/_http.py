"""HTTP for the network providers: retries, a token-bucket rate limit, verified downloads.

* One ``requests.Session`` per thread (sessions are not thread-safe), shared
  rate limit per provider.
* Retries with exponential backoff and full jitter on 429, 5xx, timeouts,
  connection resets, bodies cut short and images that do not decode, honouring
  ``Retry-After`` (seconds or an HTTP date).
* Secrets (API keys, tokens) are scrubbed from every message this module
  builds, and from urllib3's debug log lines, so ``-v`` never prints a key.
* ``RawCache`` is a content-addressed store of raw downloads: a download is
  written to a temporary file, decoded with Pillow (verify, then a full load)
  and only then renamed under its sha256, so a truncated image is never kept.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import random
import re
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar
from urllib.parse import urlsplit

import requests
import requests.utils

from core.errors import ProviderError
from core.retry import retry_after_s as _retry_after_s

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

# Query parameters and headers whose values are secrets, wherever they appear.
_SECRET_PARAM = re.compile(r"(?i)\b(key|access_token|token|signature|client_secret)=([^&\s'\"]+)")
_SECRET_HEADER = re.compile(r"(?i)(authorization['\"]?\s*[:=]\s*['\"]?(?:oauth|bearer|token)?\s*)([^\s'\",}]+)")

_secrets_lock = threading.Lock()
_SECRETS: set[str] = set()


def register_secret(value: str | None) -> None:
    """Remember ``value`` so ``scrub`` removes it from any text, wherever it appears."""
    if value and len(value) >= 4:
        with _secrets_lock:
            _SECRETS.add(value)
        _install_log_filter()


def secret_from_env(name: str, how_to_get_one: str) -> str:
    """Return the secret in environment variable ``name`` (registered for scrubbing), or raise.

    The message names the variable and says how to get a value; it never shows one.
    """
    value = os.environ.get(name, "").strip()
    if not value:
        msg = f"{name} is not set; {how_to_get_one}, or use --provider render."
        raise ProviderError(msg)
    register_secret(value)
    return value


def scrub(text: object) -> str:
    """Return ``text`` with every registered secret and every ``key=...`` value replaced by ``***``."""
    s = str(text)
    with _secrets_lock:
        secrets = sorted(_SECRETS, key=len, reverse=True)
    for sec in secrets:
        s = s.replace(sec, "***")
    s = _SECRET_PARAM.sub(lambda m: f"{m.group(1)}=***", s)
    s = _SECRET_HEADER.sub(lambda m: f"{m.group(1)}***", s)
    return s


class _ScrubFilter(logging.Filter):
    """Rewrite a log record's message with secrets removed (urllib3 logs full request URLs)."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage()
        except Exception:  # a malformed record: leave it to the handler
            return True
        clean = scrub(msg)
        if clean != msg:
            record.msg, record.args = clean, None
        return True


_filter_installed = False


def _install_log_filter() -> None:
    global _filter_installed
    if _filter_installed:
        return
    _filter_installed = True
    f = _ScrubFilter()
    for name in ("urllib3", "urllib3.connectionpool", "urllib3.util.retry", "urllib3.connection", "requests", __name__):
        logging.getLogger(name).addFilter(f)


# --------------------------------------------------------------------------- errors


class HttpFailure(Exception):
    """A request failed after every retry, or for a reason retrying cannot fix.

    The message is already scrubbed of secrets.
    """

    def __init__(self, message: str, *, status: int | None = None, retryable: bool = True):
        super().__init__(scrub(message))
        self.status = status
        self.retryable = retryable


class Retry(Exception):
    """Raised by a response check to ask for another attempt (``OVER_QUERY_LIMIT`` in a 200)."""

    def __init__(self, reason: str, *, retry_after_s: float | None = None):
        super().__init__(reason)
        self.retry_after_s = retry_after_s


class BadImageError(ValueError):
    """Downloaded bytes are not a whole, decodable image."""


# --------------------------------------------------------------------------- rate limit


class RateLimiter:
    """Token bucket: at most ``rate_per_s`` acquisitions per second, bursts of ``burst``.

    A non-positive rate means unlimited. Thread-safe; waiting threads sleep
    outside the lock.
    """

    def __init__(self, rate_per_s: float, burst: int = 1):
        self.rate = float(rate_per_s)
        self.capacity = max(1.0, float(burst))
        self._tokens = self.capacity
        self._last = time.monotonic()
        self._lock = threading.Lock()

    def acquire(self) -> float:
        """Take one token, sleeping until one is free; return the seconds waited."""
        if self.rate <= 0:
            return 0.0
        waited = 0.0
        while True:
            with self._lock:
                now = time.monotonic()
                self._tokens = min(self.capacity, self._tokens + (now - self._last) * self.rate)
                self._last = now
                if self._tokens >= 1.0:
                    self._tokens -= 1.0
                    return waited
                need = (1.0 - self._tokens) / self.rate
            time.sleep(need)
            waited += need


# --------------------------------------------------------------------------- client


@dataclass(frozen=True)
class HttpSettings:
    timeout_s: float = 30.0
    max_retries: int = 5
    backoff_base_s: float = 0.5
    backoff_max_s: float = 60.0
    retry_after_max_s: float = 300.0
    rate_per_s: float = -1.0
    burst: int = 1
    user_agent: str = "talk2nav-toolkit/0.1 (+panos stage)"

    @classmethod
    def from_panos(cls, cfg, *, default_rate_per_s: float) -> "HttpSettings":
        """Build the client settings from a ``[panos]`` config (``rate_per_s = 0`` means the provider default)."""
        return cls(
            timeout_s=cfg.timeout_s,
            max_retries=cfg.max_retries,
            backoff_base_s=cfg.backoff_base_s,
            backoff_max_s=cfg.backoff_max_s,
            rate_per_s=cfg.rate_per_s if cfg.rate_per_s != 0 else default_rate_per_s,
            burst=max(1, cfg.burst or cfg.workers or 16),
        )


@dataclass
class Response:
    status: int
    headers: dict[str, str]
    content: bytes
    url: str  # scrubbed

    def json(self) -> Any:
        try:
            return json.loads(self.content.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            msg = f"{self.url} answered HTTP {self.status} with a body that is not JSON ({e})"
            raise HttpFailure(msg, status=self.status) from None


class HttpClient:
    """Retrying, rate-limited HTTP with one session per thread.

    ``request`` returns the response for any status that retrying cannot change
    (2xx, 3xx, most 4xx) and leaves its meaning to the caller; it retries 429,
    5xx, timeouts, resets, short bodies and whatever ``check`` rejects.
    """

    RETRY_STATUSES = frozenset({408, 425, 429, 500, 502, 503, 504})

    def __init__(self, settings: HttpSettings, *, headers: dict[str, str] | None = None, secrets: Iterable[str] = (),
                 name: str = "http"):
        self.settings = settings
        self.name = name
        self.headers = {"User-Agent": settings.user_agent, **(headers or {})}
        for s in secrets:
            register_secret(s)
        _install_log_filter()
        self.limiter = RateLimiter(settings.rate_per_s, settings.burst)
        self._local = threading.local()
        self._env_cache: dict[tuple[str, str], tuple[dict[str, str], bool | str]] = {}
        self._sessions: list[Any] = []
        self._sessions_lock = threading.Lock()
        self.n_requests = 0
        self.n_retries = 0
        self._count_lock = threading.Lock()

    def _session(self):
        s = getattr(self._local, "session", None)
        if s is None:
            s = requests.Session()
            s.headers.update(self.headers)
            # requests re-reads proxy, netrc and CA settings from the environment on every
            # request (about 2 ms each); read them once per host instead (see _env_for).
            s.trust_env = False
            self._local.session = s
            with self._sessions_lock:
                self._sessions.append(s)
        return s

    def _env_for(self, url: str) -> tuple[dict[str, str], bool | str]:
        """Proxies (honouring NO_PROXY) and CA bundle from the environment, cached per scheme and host."""
        parts = urlsplit(url)
        key = (parts.scheme, parts.netloc)
        hit = self._env_cache.get(key)
        if hit is None:
            proxies = requests.utils.get_environ_proxies(f"{parts.scheme}://{parts.netloc}/")
            verify = os.environ.get("REQUESTS_CA_BUNDLE") or os.environ.get("CURL_CA_BUNDLE") or True
            hit = self._env_cache[key] = (dict(proxies), verify)
        return hit

    def close(self) -> None:
        with self._sessions_lock:
            for s in self._sessions:
                s.close()
            self._sessions.clear()
        self._local = threading.local()

    def request(
        self,
        method: str,
        url: str,
        *,
        params: dict[str, Any] | None = None,
        json: Any = None,
        headers: dict[str, str] | None = None,
        check: Callable[[Response], Any] | None = None,
        what: str = "",
    ) -> tuple[Response, Any]:
        """Send one request with retries; return ``(response, check(response))``.

        ``check`` runs on every final (non-retryable status) response; it may
        raise ``Retry`` for another attempt or ``BadImageError``/``ValueError``
        for a body that is not whole. After the last attempt ``HttpFailure``
        carries the last reason.
        """
        st = self.settings
        label = what or f"{method} {scrub(_strip_query(url))}"
        last_reason = ""
        last_status: int | None = None
        for attempt in range(st.max_retries + 1):
            if attempt:
                with self._count_lock:
                    self.n_retries += 1
            self.limiter.acquire()
            with self._count_lock:
                self.n_requests += 1
            retry_after: float | None = None
            try:
                proxies, verify = self._env_for(url)
                r = self._session().request(
                    method, url, params=params, json=json, headers=headers, timeout=st.timeout_s, proxies=proxies,
                    verify=verify,
                )
                content = r.content  # reads the whole body: a cut connection raises here
                resp = Response(r.status_code, dict(r.headers), content, scrub(_strip_query(r.url)))
            except requests.Timeout:
                last_reason, last_status = f"{label}: timed out after {st.timeout_s:g} s", None
            except (requests.ConnectionError, requests.exceptions.ChunkedEncodingError,
                    requests.exceptions.ContentDecodingError) as e:
                last_reason, last_status = f"{label}: connection failed ({_short(e)})", None
            except requests.RequestException as e:  # invalid URL and the like: retrying will not help
                msg = f"{label}: {_short(e)}"
                raise HttpFailure(msg, retryable=False) from None
            else:
                if resp.status in self.RETRY_STATUSES:
                    retry_after = _retry_after_s(resp.headers.get("Retry-After"))
                    last_reason, last_status = f"{label}: HTTP {resp.status}{_body_hint(resp)}", resp.status
                else:
                    try:
                        checked = check(resp) if check else None
                    except Retry as e:
                        retry_after = e.retry_after_s
                        last_reason, last_status = f"{label}: {e}", resp.status
                    except (BadImageError, ValueError) as e:
                        last_reason, last_status = f"{label}: {e}", resp.status
                    else:
                        return resp, checked
            if attempt == st.max_retries:
                break
            delay = min(st.backoff_max_s, st.backoff_base_s * (2**attempt)) * random.random()
            if retry_after is not None:
                delay = max(delay, min(retry_after, st.retry_after_max_s))
            log.debug("retrying %s in %.2f s (attempt %d): %s", label, delay, attempt + 1, scrub(last_reason))
            time.sleep(delay)
        msg = f"{last_reason} (gave up after {st.max_retries + 1} attempts)"
        raise HttpFailure(msg, status=last_status, retryable=True)

    def get_json(self, url: str, *, params=None, headers=None, check=None, what: str = "") -> tuple[Response, Any]:
        """GET and parse JSON; ``check(resp, data)`` may raise ``Retry``."""

        def _check(resp: Response):
            data = resp.json() if resp.content else None
            if check is not None:
                check(resp, data)
            return data

        return self.request("GET", url, params=params, headers=headers, check=_check, what=what)

    def get_image(self, url: str, *, cache: RawCache | None, cache_key: str, params=None, headers=None,
                  what: str = "") -> bytes:
        """Download an image, verified whole, through the content-addressed cache.

        A 4xx other than 429 raises ``HttpFailure(retryable=False)`` with the status.
        """
        if cache is not None:
            hit = cache.get(cache_key)
            if hit is not None:
                return hit

        def _check(resp: Response):
            if resp.status >= 300:
                msg = f"{what or resp.url}: HTTP {resp.status}{_body_hint(resp)}"
                raise HttpFailure(msg, status=resp.status, retryable=False)
            if cache is not None:
                return cache.put_verified(cache_key, resp.content)
            verify_image_bytes(resp.content)
            return resp.content

        _, data = self.request("GET", url, params=params, headers=headers, check=_check, what=what)
        return data


def _strip_query(url: str) -> str:
    return url.split("?", 1)[0]


def _short(e: BaseException) -> str:
    s = scrub(e)
    return s if len(s) <= 300 else s[:297] + "..."


def _body_hint(resp: Response) -> str:
    """A short, scrubbed hint from an error body (Google and Mapillary put a message in JSON)."""
    if not resp.content or len(resp.content) > 20000:
        return ""
    ctype = resp.headers.get("Content-Type", "")
    if "json" not in ctype and not resp.content.lstrip().startswith(b"{"):
        return ""
    try:
        data = resp.json()
    except HttpFailure:
        return ""
    err = data.get("error") if isinstance(data, dict) else None
    if isinstance(err, dict):
        bits = [str(err.get(k)) for k in ("status", "message") if err.get(k)]
        return (" " + ": ".join(bits))[:300] if bits else ""
    if isinstance(data, dict) and data.get("error_message"):
        return " " + str(data["error_message"])[:300]
    return ""


# --------------------------------------------------------------------------- images


def verify_image_bytes(data: bytes) -> tuple[int, int]:
    """Decode ``data`` fully (Pillow ``verify`` then ``load``); return (width, height)."""
    from PIL import Image

    if not data:
        raise BadImageError("the image is empty")
    try:
        with Image.open(io.BytesIO(data)) as im:
            im.verify()
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            return im.size
    except Exception as e:  # Pillow raises OSError, SyntaxError, struct.error ... for bad data
        msg = f"the image does not decode ({type(e).__name__}: {e}); it is truncated or not an image"
        raise BadImageError(msg) from None


def verify_image_file(path: str | os.PathLike) -> tuple[int, int]:
    """Decode the file at ``path`` fully; return (width, height)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            im.load()
            return im.size
    except Exception as e:
        msg = f"the image does not decode ({type(e).__name__}: {e}); it is truncated or not an image"
        raise BadImageError(msg) from None


class RawCache:
    """Content-addressed store of raw downloads.

    ``objects/<aa>/<sha256>`` holds the bytes; ``refs/<aa>/<sha256 of the key>``
    names the object a request key resolved to. Keys are built by the providers
    from ids (never from URLs carrying a key), and hashed, so file names leak
    nothing. Writes go to a temporary file and are renamed.
    """

    def __init__(self, root: str | os.PathLike, *, durable: bool = False):
        self.root = Path(root)
        self.durable = durable
        self.hits = 0
        self.misses = 0

    def _ref(self, key: str) -> Path:
        h = hashlib.sha256(key.encode("utf-8")).hexdigest()
        return self.root / "refs" / h[:2] / h

    def _obj(self, digest: str) -> Path:
        return self.root / "objects" / digest[:2] / digest

    def get(self, key: str) -> bytes | None:
        ref = self._ref(key)
        try:
            digest = ref.read_text(encoding="ascii").strip()
            data = self._obj(digest).read_bytes()
        except (FileNotFoundError, NotADirectoryError, UnicodeDecodeError):
            self.misses += 1
            return None
        if hashlib.sha256(data).hexdigest() != digest:  # a damaged object: fetch again
            self.misses += 1
            return None
        self.hits += 1
        return data

    def put_verified(self, key: str, data: bytes) -> bytes:
        """Store ``data`` if it decodes as a whole image; raise ``BadImageError`` otherwise."""
        digest = hashlib.sha256(data).hexdigest()
        obj = self._obj(digest)
        if not obj.exists():
            _write_then_rename(obj, data, verify=verify_image_file, fsync=self.durable)
        _write_then_rename(self._ref(key), digest.encode("ascii"), fsync=self.durable)
        return data


def _write_then_rename(path: Path, data: bytes, *, verify: Callable[[Path], Any] | None = None,
                       fsync: bool = False) -> None:
    """Write ``data`` beside ``path`` (fsync if asked), optionally verify the temp file, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        if verify is not None:
            verify(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# --------------------------------------------------------------------------- pool


def run_bounded(executor: Executor, fn: Callable[[T], R], items: Iterable[T], *,
                window: int) -> Iterator[tuple[T, Future]]:
    """Submit ``fn(item)`` with at most ``window`` in flight; yield ``(item, future)`` as each finishes.

    Keeps memory flat for 400,000 nodes and lets the caller stop early: closing
    the generator cancels what has not started.
    """
    pending: dict[Future, T] = {}
    it = iter(items)
    exhausted = False
    try:
        while True:
            while not exhausted and len(pending) < window:
                try:
                    item = next(it)
                except StopIteration:
                    exhausted = True
                    break
                pending[executor.submit(fn, item)] = item
            if not pending:
                return
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                yield pending.pop(fut), fut
    finally:
        for fut in pending:
            fut.cancel()
