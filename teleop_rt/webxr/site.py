"""The WebXR page's files, served by the operator link's own listener.

websockets calls :meth:`StaticSite.process_request` for every HTTP request on
the link's port, before its WebSocket handshake: a plain ``GET`` gets a file
(or 404), an upgrade goes on to the link, after a same-origin check. The page
loads from ``https://HOST:PORT/`` and opens ``wss://HOST:PORT/`` on that same
origin, so nothing else needs to be allowed; any other page's ``Origin`` is
refused (403), as the link refuses web pages without this hook. The link
itself still checks everything the page sends (token, schema, bounds).

The files are read once at start-up into memory (about 1 MB with the vendored
three.js and IWER); request paths are looked up in that table, never joined
onto the file system, so ``..`` cannot reach anything else. The token never
appears in a request: the page carries it in the URL fragment, which browsers
do not send.
"""

from __future__ import annotations

import http
import ipaddress
import logging
import socket
from collections.abc import Iterable
from importlib import resources
from pathlib import Path
from urllib.parse import unquote, urlsplit

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

logger = logging.getLogger(__name__)

_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".md": "text/plain; charset=utf-8",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    "": "text/plain; charset=utf-8",  # LICENSE files
}

# Same-origin everything; blob: for the decoded frames, wss: is covered by 'self'
# in current browsers but named for older ones.
_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self' wss:; worker-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)


def static_root() -> Path:
    """The folder of the page's files (package data)."""
    return Path(str(resources.files("teleop_rt.webxr") / "static"))


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name.strip("[]"))
    except ValueError:
        return False
    return True


class StaticSite:
    """The page's files and the same-origin rule for the link's upgrades.

    Args:
        root: folder with ``index.html`` (default: the package's ``static/``).
        hostnames: host names (besides IP literals) the page may be loaded
            from: ``localhost``, this machine's name, the certificate's names.
            A ``Host`` outside them is refused, so a DNS-rebound name cannot
            pose as this origin.
    """

    def __init__(self, root: Path | None = None, hostnames: Iterable[str] = ()) -> None:
        self.root = Path(root) if root is not None else static_root()
        if not (self.root / "index.html").is_file():
            raise FileNotFoundError(f"the WebXR page is missing: no index.html in {self.root}")
        self.files: dict[str, tuple[bytes, str]] = {}
        for path in sorted(self.root.rglob("*")):
            if path.is_file():
                rel = "/" + path.relative_to(self.root).as_posix()
                self.files[rel] = (path.read_bytes(), _TYPES.get(path.suffix, "application/octet-stream"))
        self.files["/"] = self.files["/index.html"]
        hostname = socket.gethostname()
        self.hostnames = {n.lower() for n in ("localhost", hostname, f"{hostname}.local", *hostnames) if n}
        self.served = 0
        self.refused = 0

    def _host_ok(self, host_header: str) -> bool:
        try:
            name = urlsplit(f"//{host_header}").hostname or ""
        except ValueError:
            return False
        return _is_ip(name) or name.lower() in self.hostnames

    def _respond(self, status: http.HTTPStatus, body: bytes, content_type: str, extra: dict[str, str] | None = None) -> Response:
        headers = Headers()
        headers["Content-Type"] = content_type
        headers["Content-Length"] = str(len(body))
        headers["Cache-Control"] = "no-cache"
        headers["X-Content-Type-Options"] = "nosniff"
        headers["Referrer-Policy"] = "no-referrer"
        headers["Content-Security-Policy"] = _CSP
        headers["Permissions-Policy"] = "xr-spatial-tracking=(self)"
        headers["Connection"] = "close"
        for key, value in (extra or {}).items():
            headers[key] = value
        return Response(status.value, status.phrase, headers, body)

    def _refuse(self, status: http.HTTPStatus, why: str) -> Response:
        self.refused += 1
        return self._respond(status, f"{status.value} {status.phrase}: {why}\n".encode(), "text/plain; charset=utf-8")

    def process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """websockets' hook: a file for a plain GET, None (go on) for a same-origin upgrade, else 403/404."""
        headers = request.headers
        host = headers.get("Host", "")
        if not self._host_ok(host):
            return self._refuse(http.HTTPStatus.FORBIDDEN, "unknown host name")
        if "websocket" in headers.get("Upgrade", "").lower():
            origin = headers.get("Origin")
            if origin is not None and origin.lower() != f"https://{host}".lower():
                logger.warning("webxr: refused a WebSocket from origin %r (the page's origin is https://%s)", origin, host)
                return self._refuse(http.HTTPStatus.FORBIDDEN, "cross-origin WebSocket")
            return None  # the operator link's handshake; native clients send no Origin
        path = unquote(urlsplit(request.path).path)
        found = self.files.get(path)
        if found is None:
            return self._refuse(http.HTTPStatus.NOT_FOUND, "no such file")
        self.served += 1
        body, content_type = found
        return self._respond(http.HTTPStatus.OK, body, content_type)
