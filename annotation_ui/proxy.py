"""Behind a reverse proxy: trust ``X-Forwarded-*`` only from the proxies named in ``TRUSTED_PROXIES``.

A study runs the app under gunicorn on 127.0.0.1, behind nginx or Caddy that
ends TLS (``deploy/``). The proxy says who the client was and how they came in:
``X-Forwarded-For`` (the client's address), ``X-Forwarded-Proto`` (``https``),
``X-Forwarded-Host`` and ``X-Forwarded-Port``. Anyone can send those headers,
so they count only on a request whose direct peer (``REMOTE_ADDR``) is a
trusted proxy: :class:`TrustedProxyFix` hands such a request to werkzeug's
``ProxyFix`` and every other request to the app untouched. After it,
``request.remote_addr`` is the real client (the admin sign-in throttle counts
by it; gunicorn's access log shows it) and ``request.is_secure`` says whether
the client used HTTPS (the admin cookie is then ``Secure`` and responses carry
HSTS, see ``annotation_ui.security``).

``TRUSTED_PROXIES`` is a comma-separated list of addresses or CIDR networks
(``127.0.0.1``, ``10.0.0.0/8``, ``::1``); empty (the default) trusts nobody's
forwarded headers. ``TRUSTED_PROXY_HOPS`` (default 1) is how many proxies in a
row append to ``X-Forwarded-For`` (2 for a cloud load balancer in front of
nginx): the app takes that many values from the right, never one a client wrote.
"""

from __future__ import annotations

import ipaddress
from typing import Iterable

from werkzeug.middleware.proxy_fix import ProxyFix

from .settings import SettingsError

Network = ipaddress.IPv4Network | ipaddress.IPv6Network


def parse_trusted_proxies(raw) -> tuple[Network, ...]:
    """Return the networks of a ``TRUSTED_PROXIES`` value; raise ``SettingsError`` naming the bad entry."""
    if raw is None:
        return ()
    if isinstance(raw, str):
        entries = [e.strip() for e in raw.split(",")]
    elif isinstance(raw, (list, tuple, set, frozenset)):
        entries = [str(e).strip() for e in raw]
    else:
        msg = (f"TRUSTED_PROXIES must be a comma-separated string of proxy addresses or CIDR networks, "
               f"got a {type(raw).__name__}.")
        raise SettingsError(msg)
    nets: list[Network] = []
    for e in entries:
        if not e:
            continue
        if e == "*":
            msg = ("TRUSTED_PROXIES entry '*' would let any client forge its address and scheme; "
                   "name your proxy's address instead (e.g. 127.0.0.1).")
            raise SettingsError(msg)
        try:
            net = ipaddress.ip_network(e, strict=True)
        except ValueError:
            try:
                loose = ipaddress.ip_network(e, strict=False)
            except ValueError:
                msg = (f"TRUSTED_PROXIES entry {e!r} is not an IP address or CIDR network "
                       f"(e.g. 127.0.0.1, 10.0.0.0/8, ::1).")
                raise SettingsError(msg) from None
            msg = f"TRUSTED_PROXIES entry {e!r} has host bits set; write the network as {loose}."
            raise SettingsError(msg) from None
        if net not in nets:
            nets.append(net)
    return tuple(nets)


def parse_hops(raw) -> int:
    """Return ``TRUSTED_PROXY_HOPS`` as an int from 1 to 16; raise ``SettingsError`` otherwise."""
    hops = None
    if isinstance(raw, int) and not isinstance(raw, bool):
        hops = raw
    elif isinstance(raw, str) and raw.strip().isdigit():
        hops = int(raw.strip())
    if hops is None or not 1 <= hops <= 16:
        msg = f"TRUSTED_PROXY_HOPS must be a whole number of proxies from 1 to 16, got {raw!r}."
        raise SettingsError(msg)
    return hops


class TrustedProxyFix:
    """WSGI middleware: werkzeug's ``ProxyFix`` for requests from a trusted proxy, nothing for the rest.

    ``X-Forwarded-For``, ``-Proto``, ``-Host`` and ``-Port`` are each trusted ``hops``
    values deep (``X-Forwarded-Prefix`` never). A request from any other peer, even
    one that sends those headers, reaches the app as it came.
    """

    def __init__(self, app, trusted: Iterable[Network], *, hops: int = 1):
        self.app = app
        self.trusted = tuple(trusted)
        self.hops = hops
        self.fixed = ProxyFix(app, x_for=hops, x_proto=hops, x_host=hops, x_port=hops, x_prefix=0)
        self._verdicts: dict[str, bool] = {}

    def is_trusted(self, addr: str | None) -> bool:
        """Return True when ``addr`` (a peer's ``REMOTE_ADDR``) is in one of the trusted networks."""
        if not addr:
            return False
        hit = self._verdicts.get(addr)
        if hit is not None:
            return hit
        try:
            ip = ipaddress.ip_address(addr.split("%", 1)[0])
        except ValueError:
            ok = False
        else:
            if ip.version == 6 and ip.ipv4_mapped is not None:  # ::ffff:127.0.0.1 on a dual-stack socket
                ip = ip.ipv4_mapped
            ok = any(ip in net for net in self.trusted)
        if len(self._verdicts) > 4096:
            self._verdicts.clear()
        self._verdicts[addr] = ok
        return ok

    def __call__(self, environ, start_response):
        if self.is_trusted(environ.get("REMOTE_ADDR")):
            return self.fixed(environ, start_response)
        return self.app(environ, start_response)


def parse_hsts_max_age(raw) -> int:
    """Return ``HSTS_MAX_AGE_S`` as a whole number of seconds (0: no HSTS); raise ``SettingsError`` otherwise."""
    age = None
    if isinstance(raw, int) and not isinstance(raw, bool):
        age = raw
    elif isinstance(raw, str) and raw.strip().isdigit():
        age = int(raw.strip())
    elif raw is None:
        age = 0
    if age is None or age < 0:
        msg = f"HSTS_MAX_AGE_S must be a whole number of seconds (0 sends no HSTS; 31536000 is a year), got {raw!r}."
        raise SettingsError(msg)
    return age


def check_settings(config) -> None:
    """Check ``TRUSTED_PROXIES``, ``TRUSTED_PROXY_HOPS`` and ``HSTS_MAX_AGE_S``; a bad one raises ``SettingsError``."""
    parse_trusted_proxies(config.get("TRUSTED_PROXIES"))
    parse_hops(config.get("TRUSTED_PROXY_HOPS", 1))
    parse_hsts_max_age(config.get("HSTS_MAX_AGE_S"))


def install(app) -> None:
    """Wrap ``app.wsgi_app`` per ``TRUSTED_PROXIES`` (nothing when empty); a bad setting raises ``SettingsError``."""
    trusted = parse_trusted_proxies(app.config.get("TRUSTED_PROXIES"))
    hops = parse_hops(app.config.get("TRUSTED_PROXY_HOPS", 1))
    if trusted:
        app.wsgi_app = TrustedProxyFix(app.wsgi_app, trusted, hops=hops)
