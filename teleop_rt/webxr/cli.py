"""CLI glue of the WebXR page: ``serve --webxr --cert --key``, the URL and fingerprint it prints."""

from __future__ import annotations

import argparse
from pathlib import Path

from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.webxr.certs import CertificateError
from teleop_rt.webxr.link import WebXRConfig, WebXRLink, page_url, webxr_link_config


def add_serve_flags(p: argparse.ArgumentParser) -> None:
    """``--webxr``, ``--cert``, ``--key`` on ``teleop-rt serve``."""
    p.add_argument(
        "--webxr",
        action="store_true",
        help="serve the WebXR operator page over HTTPS on the link's port (the link becomes wss://; see docs/webxr.md)",
    )
    p.add_argument(
        "--cert", type=Path, default=None, help="with --webxr: PEM certificate (default: one generated under ~/.config/teleop-rt)"
    )
    p.add_argument("--key", type=Path, default=None, help="with --webxr: PEM private key of --cert")


def webxr_link_from_args(args: argparse.Namespace, link: OperatorLinkConfig) -> WebXRLink | None:
    """The WebXR listener for ``serve``'s flags, or None without ``--webxr``.

    Raises:
        argparse.ArgumentTypeError: ``--cert/--key`` without ``--webxr``, or an unusable certificate.
    """
    if not args.webxr:
        if args.cert is not None or args.key is not None:
            raise argparse.ArgumentTypeError("--cert/--key need --webxr")
        return None
    try:
        return webxr_link_config(link, WebXRConfig(cert=args.cert, key=args.key))
    except CertificateError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def announce(webxr: WebXRLink, host: str, port: int) -> None:
    """Print where the page is and the certificate to expect (never the token)."""
    cert = webxr.certificate
    kind = "generated, self-signed" if cert.generated else "yours"
    print(
        f"teleop-rt: WebXR page at {page_url(host, port)} (open it in the headset's browser; enter the token there, or add #token=... to the URL)",
        flush=True,
    )
    print(f"teleop-rt: certificate {cert.cert_path} ({kind}) SHA-256 {cert.fingerprint}", flush=True)
