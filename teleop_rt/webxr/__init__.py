"""The WebXR operator page: served over HTTPS by the operator link's own listener.

``teleop-rt serve --webxr`` turns the link's port into ``https://`` + ``wss://``
on one origin (:func:`webxr_link_config`); the page (``static/``: plain ES
modules, vendored three.js) is the headset client. See docs/webxr.md.
"""

from teleop_rt.webxr.certs import Certificate, CertificateError, default_config_dir, ensure_certificate
from teleop_rt.webxr.link import WebXRConfig, WebXRLink, page_url, webxr_link_config
from teleop_rt.webxr.site import StaticSite, static_root

__all__ = [
    "Certificate",
    "CertificateError",
    "StaticSite",
    "WebXRConfig",
    "WebXRLink",
    "default_config_dir",
    "ensure_certificate",
    "page_url",
    "static_root",
    "webxr_link_config",
]
