"""The WebXR page's server side: certificate, HTTPS files and wss on one port, same-origin rule (no browser)."""

from __future__ import annotations

import asyncio
import hashlib
import http.client
import json
import logging
import ssl
import stat
from pathlib import Path

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from teleop_rt.cli import main
from teleop_rt.operator.server import OperatorLinkConfig, OperatorLinkServer
from teleop_rt.webxr import CertificateError, WebXRConfig, ensure_certificate, webxr_link_config
from teleop_rt.webxr.cli import announce

TOKEN = "s3cret-webxr-token-XYZ"


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("config")
    webxr = webxr_link_config(OperatorLinkConfig(port=0, token=TOKEN), WebXRConfig(config_dir=folder))
    with OperatorLinkServer(webxr.link) as link:
        yield webxr, link


def _client_ssl(cert: Path) -> ssl.SSLContext:
    return ssl.create_default_context(cafile=str(cert))  # verifies the chain and the name 127.0.0.1


def _get(port: int, cert: Path, path: str, host: str | None = None) -> tuple[int, dict[str, str], bytes]:
    conn = http.client.HTTPSConnection("127.0.0.1", port, context=_client_ssl(cert), timeout=30)
    try:
        conn.putrequest("GET", path, skip_host=host is not None)
        if host is not None:
            conn.putheader("Host", host)
        conn.endheaders()
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


def test_certificate_generated_once_kept_private_and_fingerprinted(tmp_path: Path) -> None:
    first = ensure_certificate(config_dir=tmp_path)
    assert first.generated and first.cert_path.parent == tmp_path
    assert stat.S_IMODE(first.key_path.stat().st_mode) == 0o600
    assert {"localhost", "127.0.0.1"} <= set(first.names)
    der = ssl.PEM_cert_to_DER_cert(first.cert_path.read_text())
    assert first.fingerprint == ":".join(f"{b:02X}" for b in hashlib.sha256(der).digest())
    again = ensure_certificate(config_dir=tmp_path)
    assert again.fingerprint == first.fingerprint  # reused: the headset's exception stays valid
    # a generated certificate that does not cover the bound address is renewed
    wider = ensure_certificate(config_dir=tmp_path, host="10.11.12.13")
    assert "10.11.12.13" in wider.names and wider.fingerprint != first.fingerprint


def test_user_certificate_errors_are_clear(tmp_path: Path) -> None:
    made = ensure_certificate(config_dir=tmp_path / "a")
    mine = ensure_certificate(made.cert_path, made.key_path)
    assert not mine.generated and mine.fingerprint == made.fingerprint
    with pytest.raises(CertificateError, match="both --cert and --key"):
        ensure_certificate(cert=made.cert_path)
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a certificate")
    with pytest.raises(CertificateError, match="cannot read the certificate"):
        ensure_certificate(garbage, made.key_path)
    other = ensure_certificate(config_dir=tmp_path / "b")
    with pytest.raises(CertificateError, match="cannot load"):
        ensure_certificate(made.cert_path, other.key_path)  # a key of another certificate


def test_cli_refuses_bad_certificate_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--token", "t", "--cert", str(tmp_path / "c.pem")]) == 2
    assert "--cert/--key need --webxr" in capsys.readouterr().err
    assert main(["serve", "--token", "t", "--webxr", "--cert", str(tmp_path / "c.pem")]) == 2
    assert "both --cert and --key" in capsys.readouterr().err


def test_page_and_vendored_libraries_served_over_https(served) -> None:
    webxr, link = served
    cert = webxr.certificate.cert_path
    status, headers, body = _get(link.port, cert, "/")
    assert status == 200 and headers["content-type"].startswith("text/html")
    assert b'src="/js/main.js"' in body
    assert "default-src 'self'" in headers["content-security-policy"]  # no CDN can load
    status, headers, body = _get(link.port, cert, "/js/convert.js")
    assert status == 200 and headers["content-type"].startswith("text/javascript")
    status, _, body = _get(link.port, cert, "/vendor/three/three.core.min.js")
    assert status == 200 and b'"180"' in body  # three.js r180, pinned
    for lic in ("/vendor/three/LICENSE", "/vendor/iwer/LICENSE"):
        status, _, body = _get(link.port, cert, lic)
        assert status == 200 and b"Permission is hereby granted" in body  # the MIT licence text
    status, _, body = _get(link.port, cert, "/vendor/iwer/iwer.module.min.js")
    assert status == 200 and b"2.5.0" in body


@pytest.mark.parametrize("path", ["/nope.js", "/../pyproject.toml", "/%2e%2e/pyproject.toml", "/js/../../site.py", "/js/"])
def test_unknown_paths_are_404(served, path: str) -> None:
    webxr, link = served
    status, _, _ = _get(link.port, webxr.certificate.cert_path, path)
    assert status == 404


def test_unknown_host_name_is_refused(served) -> None:
    webxr, link = served
    status, _, _ = _get(link.port, webxr.certificate.cert_path, "/", host=f"attacker.example:{link.port}")
    assert status == 403
    status, _, _ = _get(link.port, webxr.certificate.cert_path, "/", host=f"localhost:{link.port}")
    assert status == 200


def test_wss_same_origin_and_native_accepted_cross_origin_refused(served, caplog: pytest.LogCaptureFixture) -> None:
    webxr, link = served
    ctx = _client_ssl(webxr.certificate.cert_path)
    url = f"wss://127.0.0.1:{link.port}/"
    hello = json.dumps({"type": "hello", "version": 1, "token": TOKEN, "client": "test"})

    async def session(origin: str | None) -> dict:
        async with connect(url, ssl=ctx, origin=origin, open_timeout=30) as ws:  # type: ignore[arg-type]
            await ws.send(hello)
            return json.loads(await ws.recv())

    caplog.set_level(logging.DEBUG)
    assert asyncio.run(session(None))["type"] == "welcome"  # native clients send no Origin
    assert asyncio.run(session(f"https://127.0.0.1:{link.port}"))["type"] == "welcome"  # the page itself
    for foreign in ("https://attacker.example", f"http://127.0.0.1:{link.port}", "null"):
        with pytest.raises(InvalidStatus) as exc:
            asyncio.run(session(foreign))
        assert exc.value.response.status_code == 403
    with pytest.raises(Exception):  # noqa: B017 - plain ws:// on a TLS port: which error depends on where the handshake breaks
        asyncio.run(asyncio.wait_for(connect(f"ws://127.0.0.1:{link.port}/", open_timeout=10).__aenter__(), 20))
    assert link.stats().connections >= 2
    assert TOKEN not in caplog.text  # the token is never logged


def test_announce_prints_url_and_fingerprint_not_the_token(served, capsys: pytest.CaptureFixture[str]) -> None:
    webxr, link = served
    announce(webxr, "127.0.0.1", link.port)
    out = capsys.readouterr().out
    assert f"https://127.0.0.1:{link.port}/" in out
    assert webxr.certificate.fingerprint in out
    assert TOKEN not in out


def test_serve_webxr_prints_the_page_and_fingerprint(tmp_path: Path) -> None:
    """The real command: `serve --webxr` on the stand-in, a generated certificate under XDG_CONFIG_HOME."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path), "LP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "teleop_rt", "serve", "--webxr", "--token", TOKEN, "--port", "0", "--duration", "1", "--no-realtime"]
    done = subprocess.run(cmd, cwd=Path(__file__).resolve().parents[1], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    cert = ensure_certificate(config_dir=tmp_path / "teleop-rt")  # the one serve generated, reused
    assert "serving on wss://127.0.0.1:" in done.stdout
    assert "WebXR page at https://127.0.0.1:" in done.stdout and cert.fingerprint in done.stdout
    assert TOKEN not in done.stdout + done.stderr
