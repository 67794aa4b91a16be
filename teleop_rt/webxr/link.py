"""Turns an :class:`OperatorLinkConfig` into the WebXR page's HTTPS + wss listener."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.webxr.certs import Certificate, ensure_certificate
from teleop_rt.webxr.site import StaticSite


@dataclass(frozen=True)
class WebXRConfig:
    """``serve --webxr``: where the certificate comes from.

    Attributes:
        cert, key: the user's PEM certificate and key (both or neither).
        config_dir: where a generated certificate is kept (default
            ``$XDG_CONFIG_HOME/teleop-rt``).
    """

    cert: Path | None = None
    key: Path | None = None
    config_dir: Path | None = None


@dataclass(frozen=True)
class WebXRLink:
    """What :func:`webxr_link_config` built: the link's config, its certificate and its files."""

    link: OperatorLinkConfig
    certificate: Certificate
    site: StaticSite


def webxr_link_config(link: OperatorLinkConfig, config: WebXRConfig | None = None) -> WebXRLink:
    """``link`` served over TLS, with the page's files on the same port.

    The link's own ``Origin`` check is handed to the site's hook
    (:meth:`StaticSite.process_request`), which admits exactly the page's own
    origin (``https://`` + the ``Host`` it was loaded from) and clients that
    send no ``Origin``; everything else about the link is unchanged.

    Raises:
        CertificateError: unusable ``--cert/--key``.
    """
    config = config or WebXRConfig()
    certificate = ensure_certificate(config.cert, config.key, config.config_dir, link.host)
    site = StaticSite(hostnames=certificate.names)
    extra = tuple(link.allowed_origins or ())
    if extra:
        raise ValueError("allowed_origins is not supported with the WebXR page: it admits its own origin only")
    served = replace(link, ssl_context=certificate.ssl_context(), process_request=site.process_request, allowed_origins=None)
    return WebXRLink(served, certificate, site)


def page_url(host: str, port: int) -> str:
    """The page's address for ``host`` as bound (a wildcard bind shows this machine's name)."""
    import socket

    shown = socket.gethostname() or "localhost" if host in ("", "0.0.0.0", "::") else host
    if ":" in shown:
        shown = f"[{shown}]"
    return f"https://{shown}:{port}/"
