"""What every HTTP request and WebSocket passes before a route sees it, in one place.

- **Host allow-list** (:class:`HostGuard`): a request whose ``Host`` is not one of the names
  the service is reached by (loopback names, IP literals, the machine's own names, and
  ``Settings.allowed_hosts``) answers 421 and a WebSocket handshake 403. This defeats DNS
  rebinding: a page on ``evil.example`` whose name resolves to this machine still sends
  ``Host: evil.example``.
- **Body size limit** (:class:`BodyLimit`): a body above ``Settings.max_request_bytes`` answers
  413 at once, before it is read or parsed (a 24 MB list would otherwise take seconds of the
  interpreter to parse and validate).
- **Strict JSON** (:class:`StrictJsonRoute`): raw ``NaN``, ``Infinity``, ``-Infinity`` and
  numbers that overflow to infinity (``1e999``) are not JSON numbers; they answer 422 naming
  the field instead of reaching the models (whose error messages could not even be encoded).
- **Brief errors** (:func:`validation_error_response`): a 422 names each field and why, with
  at most a short excerpt of the offending input and at most ``MAX_ERRORS`` entries.

The e-stop (:data:`ESTOP_PATH`) passes the Host check and the size limit: it is refused for a
missing or wrong token only, and its route stops the robot before it reads the body
(``backend/api/routes/commands.py``). A stop must never be lost to validation.
"""

from __future__ import annotations

import ipaddress
import json
import math
from typing import Any, Iterable
from urllib.parse import urlsplit

from fastapi import HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute

ESTOP_PATH = "/api/commands/estop"
MAX_ERRORS = 10          # validation errors listed in one answer
EXCERPT = 60             # characters of an offending input quoted back
LOOPBACK_NAMES = frozenset({"localhost", "localhost.localdomain", "ip6-localhost"})


# ============================================================================ hosts and origins
def host_name(host_header: str | None) -> str | None:
    """The name of a ``Host`` header (``name``, ``name:port``, ``[v6]:port``), lower case; None if malformed."""
    if not host_header:
        return None
    try:
        parts = urlsplit("//" + host_header.strip())
        parts.port                                  # raises on a port that is not a number
    except ValueError:
        return None
    if parts.username is not None or parts.path or parts.query or parts.fragment:
        return None
    return (parts.hostname or "").lower() or None


def is_ip_literal(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        return False


class HostPolicy:
    """Which ``Host`` names and browser ``Origin`` s the service answers.

    Host: loopback names, any IP literal (a rebinding page cannot send one: its own name is in
    the header), and the extra ``names`` (the machine's own names and ``allowed_hosts``).
    Origin (WebSockets, the 3D scene): none (not a browser), the request's own origin, an
    explicitly allowed one, or a loopback origin while the service listens on loopback only.
    """

    def __init__(self, names: Iterable[str], allowed_origins: Iterable[str] = (), loopback_only: bool = True):
        self.names = frozenset(n.lower().strip("[]") for n in names if n) | LOOPBACK_NAMES
        self.allowed_origins = frozenset(o.rstrip("/").lower() for o in allowed_origins)
        self.loopback_only = loopback_only

    def host_allowed(self, host_header: str | None) -> bool:
        name = host_name(host_header)
        return name is not None and (name in self.names or is_ip_literal(name))

    def origin_allowed(self, origin: str | None, host_header: str | None) -> bool:
        if origin is None:
            return True
        if origin.rstrip("/").lower() in self.allowed_origins:
            return True
        try:
            parts = urlsplit(origin)
            parts.port                              # 'http://127.0.0.1:8000.evil.example' raises
        except ValueError:
            return False
        if parts.scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/"):
            return False
        if host_header and parts.netloc.lower() == host_header.strip().lower() and self.host_allowed(host_header):
            return True
        hostname = parts.hostname.lower()
        loopback = hostname in LOOPBACK_NAMES or (is_ip_literal(hostname)
                                                  and ipaddress.ip_address(hostname).is_loopback)
        return self.loopback_only and loopback


def host_policy(settings) -> HostPolicy:
    """The policy of a service with these :class:`~backend.config.Settings`: its bind address
    (if a name), the machine's host name and ``allowed_hosts``; loopback origins only while it
    listens on loopback."""
    import socket

    names = [*settings.allowed_hosts, socket.gethostname()]
    if settings.host not in ("0.0.0.0", "::", ""):
        names.append(settings.host)
    return HostPolicy(names, settings.allowed_origins, loopback_only=settings.is_loopback)


def _header(scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


async def _send_json(send, status: int, detail: str, headers: Iterable[tuple[bytes, bytes]] = ()) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close"), *headers]})
    await send({"type": "http.response.body", "body": body})


class HostGuard:
    """ASGI middleware: refuse requests and WebSockets whose ``Host`` the policy does not allow,
    and WebSockets from a foreign ``Origin`` (every socket: telemetry, the 3D scene, Foxglove).
    A refused WebSocket handshake is answered HTTP 403."""

    def __init__(self, app, policy: HostPolicy):
        self.app = app
        self.policy = policy

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket") or scope.get("path") == ESTOP_PATH:
            return await self.app(scope, receive, send)
        host = _header(scope, b"host")
        if scope["type"] == "websocket":
            if not self.policy.host_allowed(host):
                await send({"type": "websocket.close", "code": 1008, "reason": "host not allowed"})
            elif not self.policy.origin_allowed(_header(scope, b"origin"), host):
                await send({"type": "websocket.close", "code": 1008, "reason": "origin not allowed"})
            else:
                await self.app(scope, receive, send)
            return
        if self.policy.host_allowed(host):
            return await self.app(scope, receive, send)
        await _send_json(send, 421, f"this service does not answer to the host name {host!r}: add it to "
                                    f"allowed_hosts (CSR_ALLOWED_HOSTS) if it is one of its names")


class BodyLimit:
    """ASGI middleware: answer 413 for a request body above ``max_bytes`` without parsing it.

    A declared ``Content-Length`` above the limit is refused before a byte is read; a chunked
    body is read up to the limit and refused there. The e-stop path is exempt (its route reads a
    bounded prefix after it has stopped the robot).
    """

    def __init__(self, app, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope.get("path") == ESTOP_PATH:
            return await self.app(scope, receive, send)
        limit = self.max_bytes
        declared = _header(scope, b"content-length")
        too_big = (f"the request body is larger than the {limit:,} bytes this service accepts "
                   f"(max_request_bytes)")
        if declared is not None:
            try:
                if int(declared) > limit:
                    return await _send_json(send, 413, too_big)
            except ValueError:
                return await _send_json(send, 400, "the Content-Length header is not a number")
            return await self.app(scope, receive, send)
        # no declared length (chunked): read it here, up to the limit, then replay it
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return                                      # the client went away
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                return await _send_json(send, 413, too_big)
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)


# ============================================================================ strict JSON
class _NonFinite:
    """Marks where a raw NaN/Infinity (or an overflowing number) stood in a parsed body."""

    def __init__(self, text: str):
        self.text = text


def _parse_constant(text: str) -> _NonFinite:
    return _NonFinite(text)


def _parse_float(text: str):
    value = float(text)
    return value if math.isfinite(value) else _NonFinite(text)


def _find_non_finite(value, path: tuple) -> tuple[tuple, str] | None:
    if isinstance(value, _NonFinite):
        return path, value.text
    if isinstance(value, dict):
        for k, v in value.items():
            found = _find_non_finite(v, path + (k,))
            if found:
                return found
    elif isinstance(value, list):
        for i, v in enumerate(value):
            found = _find_non_finite(v, path + (i,))
            if found:
                return found
    return None


def parse_json_strict(data: bytes | str) -> Any:
    """JSON as RFC 8259 defines it: raises HTTPException 422 naming the field of a raw
    ``NaN``/``Infinity``/``-Infinity`` or of a number too large for a float (``1e999``), and
    of a syntax error (with its position)."""
    try:
        value = json.loads(data, parse_constant=_parse_constant, parse_float=_parse_float)
    except json.JSONDecodeError as exc:
        raise HTTPException(422, [{"loc": ["body"], "type": "json_invalid",
                                   "msg": f"the body is not valid JSON: {exc.msg} at line {exc.lineno} "
                                          f"column {exc.colno} (character {exc.pos})"}]) from None
    except (ValueError, RecursionError) as exc:      # bad UTF-8, an integer of thousands of digits
        raise HTTPException(422, [{"loc": ["body"], "type": "json_invalid",
                                   "msg": f"the body is not valid JSON: {type(exc).__name__}"}]) from None
    found = _find_non_finite(value, ())
    if found:
        path, text = found
        raise HTTPException(422, [{"loc": ["body", *path], "type": "finite_number",
                                   "msg": f"{text[:EXCERPT]} is not a finite number (JSON has no NaN or "
                                          f"infinities): send a finite number in SI units",
                                   "input": text[:EXCERPT]}])
    return value


class StrictRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            self._json = parse_json_strict(await self.body())
        return self._json


class StrictJsonRoute(APIRoute):
    """An APIRoute whose JSON bodies are parsed by :func:`parse_json_strict`."""

    def get_route_handler(self):
        handler = super().get_route_handler()

        async def strict_handler(request: Request):
            return await handler(StrictRequest(request.scope, request.receive))

        return strict_handler


# ============================================================================ brief errors
def excerpt(value) -> Any:
    """A short, JSON-safe stand-in for an offending input: scalars as they are (non-finite floats
    as text, strings cut to ``EXCERPT``), containers as their type and size only."""
    if value is None or isinstance(value, bool) or isinstance(value, int) and abs(value) < 10**15:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else repr(value)
    if isinstance(value, str):
        return value if len(value) <= EXCERPT else value[:EXCERPT] + f"... ({len(value)} characters)"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)} items"
    if isinstance(value, dict):
        return f"an object with {len(value)} fields"
    text = repr(value)
    return text if len(text) <= EXCERPT else text[:EXCERPT] + "..."


def brief_errors(errors: list[dict]) -> list[dict]:
    out = []
    for e in errors[:MAX_ERRORS]:
        item = {"loc": [p if isinstance(p, (str, int)) else str(p) for p in e.get("loc", ())],
                "msg": str(e.get("msg", ""))[:400], "type": str(e.get("type", ""))}
        if "input" in e and e.get("type") not in ("missing",):
            item["input"] = excerpt(e["input"])
        out.append(item)
    if len(errors) > MAX_ERRORS:
        out.append({"loc": ["body"], "msg": f"and {len(errors) - MAX_ERRORS} more errors", "type": "truncated"})
    return out


async def validation_error_response(request: Request, exc: RequestValidationError) -> JSONResponse:
    return JSONResponse(status_code=422, content={"detail": brief_errors(list(exc.errors()))})
