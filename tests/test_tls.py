"""``--tls``: the self-signed certificate's SHA-256 fingerprint, printed at start and shown
beside the QR code, is that of the certificate the server really presents (a tablet's
user compares the two before trusting it)."""

from __future__ import annotations

import hashlib
import json
import ssl
import urllib.request

import pytest

from navapp.devtools import CHROMIUM, chromium, start_demo
from navapp.server.web.server import certificate_fingerprint, self_signed_context


def _presented_fingerprint(port: int) -> str:
    """SHA-256 of the certificate the server sends in its TLS handshake."""
    pem = ssl.get_server_certificate(("127.0.0.1", port))
    digest = hashlib.sha256(ssl.PEM_cert_to_DER_cert(pem)).hexdigest().upper()
    return ":".join(digest[i : i + 2] for i in range(0, len(digest), 2))


@pytest.fixture(scope="module")
def tls_demo(tmp_path_factory):
    cert_dir = tmp_path_factory.mktemp("cert")
    ctx = self_signed_context(cert_dir, "127.0.0.1")
    fp = certificate_fingerprint(cert_dir)
    th, server = start_demo(tls=ctx, tls_fingerprint=fp)
    try:
        yield server, fp
    finally:
        th.stop()


def test_the_fingerprint_is_the_presented_certificate_s(tls_demo) -> None:
    server, fp = tls_demo
    assert len(fp) == 95 and fp.count(":") == 31  # 32 bytes as AB:CD:...
    assert _presented_fingerprint(server.port) == fp
    insecure = ssl.create_default_context()
    insecure.check_hostname = False
    insecure.verify_mode = ssl.CERT_NONE
    url = f"https://127.0.0.1:{server.port}/api/status"
    with urllib.request.urlopen(url, context=insecure, timeout=30) as r:
        assert json.load(r)["front_door"]["tls_fingerprint_sha256"] == fp


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed")
def test_the_front_door_shows_the_fingerprint_beside_the_qr_code(tls_demo) -> None:
    from playwright.sync_api import sync_playwright

    server, fp = tls_demo
    with sync_playwright() as p:
        browser = chromium(p)
        try:
            page = browser.new_context(ignore_https_errors=True).new_page()
            page.goto(f"https://127.0.0.1:{server.port}/")
            page.click("details.qr summary")
            shown = page.locator("#tls-fingerprint")
            shown.wait_for(state="visible", timeout=30000)
            assert shown.inner_text() == f"certificate SHA-256: {fp}"
        finally:
            browser.close()
