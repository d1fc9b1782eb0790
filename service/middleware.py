"""The service's ASGI middlewares, which answer before any route is found or any body parsed.

- ``HostGuard``: a Host header that is not RFC 3986's host and optional port, or does not name
  one of the service's own names (its loopback names, the address the request arrived on,
  HIGOC_ALLOWED_HOSTS), is a 400, token or not;
- ``BodyLimit``: a request body over HIGOC_MAX_BODY_BYTES is a 413, whether or not the
  client sent Content-Length;
- ``LoopbackGuard``: without HIGOC_API_TOKEN the service answers this machine only (bound
  beyond loopback, a foreign Host header, a write from another site or another local origin:
  403). With a token it stands aside: writes need the token (service/deps.py).

All are added by `service.app.create_app`.
"""

from __future__ import annotations

import ipaddress
import re
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from fastapi.responses import JSONResponse

from service.deps import WRITES

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
ASGIApp = Callable[[Scope, Callable[[], Awaitable[Message]], Callable[[Message], Awaitable[None]]], Awaitable[None]]


class BodyLimit:
    """Refuse request bodies over ``limit`` bytes (413) before the app parses them, whether
    or not the client sent Content-Length."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def _refuse(self, scope: Scope, receive: Any, send: Any, code: int, msg: str) -> None:
        resp = JSONResponse(
            {"detail": [{"loc": ["body"], "msg": msg, "type": "body_too_large" if code == 413 else "bad_request"}]},
            status_code=code,
        )
        await resp(scope, receive, send)

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        too_large = f"request body larger than {self.limit} bytes (HIGOC_MAX_BODY_BYTES)"
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await self._refuse(scope, receive, send, 400, "Content-Length is not an integer")
                    return
                if declared > self.limit:
                    await self._refuse(scope, receive, send, 413, too_large)
                    return
        chunks: list[bytes] = []
        size = 0
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body = message.get("body", b"")
            size += len(body)
            if size > self.limit:
                await self._refuse(scope, receive, send, 413, too_large)
                return
            chunks.append(body)
            more = message.get("more_body", False)
        data = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": data, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


# RFC 3986 section 3.2.2-3.2.3: host = IP-literal / IPv4address / reg-name, then ":" port.
# An IP literal is an IPv6 address in brackets (no zone, no IPvFuture); a reg-name is written
# here as the letters, digits, "-", "." and "_" a name of this service can hold (the rest of
# RFC 3986's reg-name, sub-delimiters and %-escapes, names no host this service answers to);
# a port is one to five digits up to 65535. Nothing else: no user info, path, query or space.
_HOST_PORT = re.compile(r"(?:\[(?P<ip6>[0-9A-Fa-f:.]+)\]|(?P<name>[A-Za-z0-9._-]+))(?::(?P<port>[0-9]{1,5}))?")
_ORIGIN = re.compile(r"(?P<scheme>https?)://(?P<hostport>[^/?#@\s]+)")
DEFAULT_PORTS = {"http": 80, "https": 443}


def parse_host(host: str) -> tuple[str, int | None] | None:
    """A Host header (or an Origin's host) as (name, port), the name lowercased without a
    final dot and an IPv6 address without its brackets: ``[::1]:8000`` gives ``("::1", 8000)``,
    ``localhost.`` gives ``("localhost", None)``. None for anything that is not RFC 3986's host
    and optional port alone (``127.0.0.1:1@evil.example``, ``[::1]evil.example``,
    ``localhost:80/evil``, ``localhost:``)."""
    m = _HOST_PORT.fullmatch(host)
    if m is None:
        return None
    port = int(m["port"]) if m["port"] is not None else None
    if port is not None and port > 65535:
        return None
    if m["ip6"] is not None:
        try:
            return str(ipaddress.IPv6Address(m["ip6"])), port
        except ValueError:
            return None
    name = m["name"].lower()
    name = name.rstrip(".") if name.strip(".") else name
    return (name, port) if name else None


def parse_origin(origin: str) -> tuple[str, str, int] | None:
    """An Origin header as (scheme, name, port), the port its scheme's default when left out;
    None for anything that is not ``http[s]://host[:port]`` (a path, user info, another scheme,
    "null")."""
    m = _ORIGIN.fullmatch(origin)
    if m is None:
        return None
    parsed = parse_host(m["hostport"])
    if parsed is None:
        return None
    scheme = m["scheme"]
    return scheme, parsed[0], parsed[1] if parsed[1] is not None else DEFAULT_PORTS[scheme]


def _name_is_loopback(name: str) -> bool:
    """``name`` (a parsed host name or an address, no port) names this machine only. Names
    are never resolved, unlike the CLI's `is_loopback`: a rebinding name resolves to 127.0.0.1
    by design."""
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def _host_is_loopback(host: str) -> bool:
    """The Host header ``host`` is well formed and names this machine only."""
    parsed = parse_host(host)
    return parsed is not None and _name_is_loopback(parsed[0])


class HostGuard:
    """Answer only requests addressed to one of the service's own names (400 otherwise, as
    Starlette's TrustedHostMiddleware, which cannot read ``[::1]:8000``). The header must be
    a host and optional port alone (`parse_host`): ``127.0.0.1:1@evil.example`` or
    ``localhost:80/evil`` is no name of this service, whatever its first characters. A page on
    evil.example whose name an attacker rebinds to 127.0.0.1 sends ``Host: evil.example``:
    without this it could read every sweep, config and error, token or not (reads need none),
    and a trailing-slash redirect would echo its name into Location.

    Own names: the loopback names (localhost, 127.0.0.0/8, [::1]) with any port; the address
    the connection arrived on (a service bound to 10.0.0.5 is reached as 10.0.0.5: no page
    can rebind to a literal address); and the names in ``allowed`` (HIGOC_ALLOWED_HOSTS; a
    leading ``*.`` takes the subdomains, ``*`` any name).
    """

    def __init__(self, app: ASGIApp, allowed: tuple[str, ...] = ()) -> None:
        self.app = app
        self.any = "*" in allowed
        self.names = frozenset(a for a in allowed if not a.startswith("*"))
        self.suffixes = tuple(a[1:] for a in allowed if a.startswith("*."))

    def own(self, host: str, server: Any) -> bool:
        """Whether the Host header ``host`` is a host and optional port (RFC 3986) naming this
        service, reached at ``server``. ``*`` in HIGOC_ALLOWED_HOSTS takes any name, never a
        malformed header."""
        parsed = parse_host(host)
        if parsed is None:
            return False
        if self.any:
            return True
        name = parsed[0]
        if _name_is_loopback(name) or name in self.names or any(name.endswith(s) for s in self.suffixes):
            return True
        return server is not None and name == str(server[0]).lower()

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        host = next((v.decode("latin-1") for k, v in scope.get("headers", []) if k == b"host"), "")
        if self.own(host, scope.get("server")):
            await self.app(scope, receive, send)
            return
        shown = host.encode("ascii", "backslashreplace").decode("ascii")[:200]
        resp = JSONResponse(
            {"detail": f"Host {shown!r} is not one of this service's names (loopback, HIGOC_ALLOWED_HOSTS)"},
            status_code=400,
        )
        await resp(scope, receive, send)


class LoopbackGuard:
    """Without HIGOC_API_TOKEN the service is open, so it answers this machine only, whoever
    started it (``higoc api``, or uvicorn on the factory directly):

    - bound beyond loopback: every request is refused (403);
    - a Host header that is not a loopback name (DNS rebinding: a page on evil.example whose
      name resolves to 127.0.0.1 would otherwise read every GET): 403;
    - a write (POST, PUT, PATCH, DELETE) a browser sends from another site (its Origin, or
      Sec-Fetch-Site: cross-site; a plain HTML form can POST a cancel): 403;
    - a write from another origin of this machine (an Origin whose scheme, host and port are
      not the request's own: the scheme it came over and its Host header, default ports
      filled in; or Sec-Fetch-Site: same-site): 403, so that only the dashboard's own pages
      can press its cancel and retry buttons.

    With a token, writes need it and the service may listen anywhere; this guard stands aside.
    """

    def __init__(self, app: ASGIApp, token_set: bool) -> None:
        self.app = app
        self.token_set = token_set

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if self.token_set or scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        why = self._refusal(scope)
        if why is None:
            await self.app(scope, receive, send)
            return
        resp = JSONResponse({"detail": why}, status_code=403)
        await resp(scope, receive, send)

    def _refusal(self, scope: Scope) -> str | None:
        server = scope.get("server")
        if server is not None and not _name_is_loopback(str(server[0])):
            return "this service has no HIGOC_API_TOKEN and answers on loopback only; set a token to listen on " + str(
                server[0]
            )
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host")
        if host is not None and not _host_is_loopback(host):
            return f"Host {host!r} is not this machine (without HIGOC_API_TOKEN only loopback names are served)"
        if scope["method"] in WRITES:
            origin = headers.get("origin")
            if origin is not None and origin != "null":
                seen = parse_origin(origin)
                if seen is None or not _name_is_loopback(seen[1]):
                    return f"cross-site request from {origin!r} refused (set HIGOC_API_TOKEN for remote clients)"
                if host is not None and seen != self._own_origin(scope, host):
                    # another scheme or port of this machine is another web app (a notebook, a
                    # dev server): its pages may not press the dashboard's buttons either
                    return f"cross-origin request from {origin!r} refused: only this service's own pages may write"
            elif origin == "null" or headers.get("sec-fetch-site") == "cross-site":
                return "cross-site request refused (set HIGOC_API_TOKEN for remote clients)"
            if headers.get("sec-fetch-site") in ("cross-site", "same-site"):
                return "cross-origin request refused: only this service's own pages may write"
        return None

    @staticmethod
    def _own_origin(scope: Scope, host: str) -> tuple[str, str, int] | None:
        """(scheme, name, port) of this request's own origin: the scheme it arrived over and
        its Host header, the port the scheme's default when the header names none."""
        parsed = parse_host(host)
        scheme = str(scope.get("scheme", "http"))
        if parsed is None or scheme not in DEFAULT_PORTS:
            return None
        return scheme, parsed[0], parsed[1] if parsed[1] is not None else DEFAULT_PORTS[scheme]
