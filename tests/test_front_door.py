"""Only the operator steers: Host, Origin and token checks, the sealed scene, the streams.

Attacks tried as a page on another site, a DNS-rebinding page, a process on the same
machine that finds viser's socket, and an unauthenticated LAN client of the Unity stream.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import os
import re
import socket
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import aiohttp
import pytest
import viser

from navapp.server.launch import demo_app
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.web.guard import DoorPolicy, split_host
from navapp.server.web.server import Server
from navapp.streams import StreamHub

VISER_PROTO = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def service():
    async def main() -> tuple[Server, StreamHub]:
        server = await Server(demo_app(image_scale=0.25, loop_s=1.0), "127.0.0.1", 0).start()
        hub = StreamHub(server.app, "127.0.0.1", 0, 0, token="tok-123")
        await hub.start()
        return server, hub

    th = AppThread(main)
    server, hub = th.start(timeout_s=60)
    assert wait_until(lambda: server.app.frames_tracked > 3, 60)
    yield th, server, hub

    async def close() -> None:
        await hub.close()

    th.call(close)
    th.stop()


def request(
    server: Server,
    path: str,
    *,
    method: str = "GET",
    body: bytes | None = None,
    headers: dict[str, str] | None = None,
) -> tuple[int, bytes]:
    """A raw HTTP request with exactly the headers given (Host included)."""
    conn = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    hdrs = {"Host": f"127.0.0.1:{server.port}", "Connection": "close", **(headers or {})}
    if body is not None:
        hdrs["Content-Length"] = str(len(body))
    head = f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in hdrs.items())
    conn.sendall(head.encode() + b"\r\n" + (body or b""))
    data = b""
    while chunk := conn.recv(65536):
        data += chunk
    conn.close()
    status = int(data.split(b" ", 2)[1])
    return status, data.partition(b"\r\n\r\n")[2]


def n_targets(th: AppThread, server: Server) -> int:
    return th.call(lambda: len(server.app.targets))


def test_cross_site_post_is_refused_and_creates_no_target(service) -> None:
    th, server, _ = service
    before = n_targets(th, server)
    body = json.dumps({"label": "C4"}).encode()
    status, reply = request(
        server,
        "/api/targets",
        method="POST",
        body=body,
        headers={"Origin": "http://evil.example", "Content-Type": "text/plain"},
    )
    assert status == 403
    assert "another origin (http://evil.example)" in json.loads(reply)["error"]
    assert n_targets(th, server) == before
    # Another port of this machine, the same host over https, and "null" are other origins.
    for origin in (f"http://127.0.0.1:{server.port + 1}", f"https://127.0.0.1:{server.port}",
                   "null"):  # fmt: skip
        status, _ = request(
            server, "/api/pulse", method="POST", body=b"{}", headers={"Origin": origin}
        )
        assert status == 403, origin
    # Without Origin but marked cross-site by the browser (Sec-Fetch-Site): refused too.
    status, reply = request(
        server, "/api/pulse", method="POST", body=b"{}", headers={"Sec-Fetch-Site": "cross-site"}
    )
    assert status == 403 and "another site" in json.loads(reply)["error"]
    assert n_targets(th, server) == before


def test_own_pages_and_scripts_keep_working(service) -> None:
    th, server, _ = service
    before = n_targets(th, server)
    own = {"Origin": f"http://127.0.0.1:{server.port}", "Content-Type": "application/json"}
    status, reply = request(
        server, "/api/targets", method="POST", body=b'{"label": "C4"}', headers=own
    )
    assert status == 201, reply
    tid = json.loads(reply)["id"]
    # A script (no Origin, no Sec-Fetch-Site) on loopback, where no token is needed.
    status, _ = request(
        server,
        f"/api/targets/{tid}",
        method="DELETE",
        headers={"Content-Type": "application/json"},
    )
    assert status == 200
    assert n_targets(th, server) == before
    # localhost is this server's name too.
    status, _ = request(server, "/", headers={"Host": f"localhost:{server.port}"})
    assert status == 200


def test_dns_rebinding_host_is_refused(service) -> None:
    _, server, _ = service
    for host in ("evil.example", f"evil.example:{server.port}", f"127.0.0.1:{server.port + 1}",
                 "127.0.0.1:notaport", ""):  # fmt: skip
        status, reply = request(server, "/api/session/pulses.csv", headers={"Host": host})
        assert status == 403, host
        assert "Host" in json.loads(reply)["error"]
    status, reply = request(server, "/api/session/pulses.csv")
    assert status == 200 and reply.startswith(b"index,")


def test_security_headers(service) -> None:
    _, server, _ = service
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/api/status") as r:
        assert r.headers["Cross-Origin-Resource-Policy"] == "same-origin"
        assert r.headers["Referrer-Policy"] == "no-referrer"
        assert "frame-ancestors 'self'" in r.headers["Content-Security-Policy"]


# ---- the scene: no way in but the front door ------------------------------------------
def listening_tcp_ports(pid: int | str = "self") -> set[int]:
    """TCP ports on which process ``pid`` listens (its socket inodes in /proc/net/tcp*)."""
    inodes = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # LISTEN
                ports.add(int(f[1].rsplit(":", 1)[1], 16))
    return ports


def test_no_port_but_the_front_door_and_streams_listens(service) -> None:
    _, server, hub = service
    assert listening_tcp_ports() == {server.port, hub.unity.port, hub.igtl.port}


def test_viser_socket_refuses_requests_without_the_secret(service) -> None:
    """A process that finds viser's private socket still gets nothing without the secret."""
    _, server, _ = service
    sealed = server.sealed
    assert oct(sealed.folder.stat().st_mode & 0o777) == "0o700"

    async def main() -> tuple[int, int, bool]:
        conn = aiohttp.UnixConnector(path=sealed.socket_path)
        async with aiohttp.ClientSession(connector=conn) as s:
            async with s.get("http://viser/index.html") as r:
                page = r.status
            try:
                ws = await s.ws_connect("http://viser/", protocols=(VISER_PROTO,))
                await ws.close()
                ws_refused = False
            except aiohttp.WSServerHandshakeError as e:
                ws_refused = e.status == 403
            async with s.get("http://viser/index.html", headers=sealed.headers) as r:
                with_secret = r.status
        return page, with_secret, ws_refused

    page, with_secret, ws_refused = asyncio.run(main())
    assert page == 403 and ws_refused
    assert with_secret == 200  # the front door's way in works


# ---- the Unity stream with a token ------------------------------------------------------
class LineClient:
    """A Unity-stream client that keeps every line it reads."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.lines: list[dict] = []
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        with self.sock.makefile("rb") as f:
            try:
                for line in f:
                    self.lines.append(json.loads(line))
            except (OSError, ValueError):
                pass

    def types(self) -> list[str]:
        return [m["type"] for m in self.lines]

    def send(self, msg: dict) -> None:
        self.sock.sendall(json.dumps(msg).encode() + b"\n")

    def close(self) -> None:
        self.sock.close()


def test_unity_client_gets_nothing_but_hello_before_auth(service) -> None:
    th, server, hub = service
    c = LineClient(hub.unity.port)
    try:
        assert wait_until(lambda: c.types()[:1] == ["hello"], 10)
        assert c.lines[0]["auth_required"] is True
        n = server.app.frames_tracked
        assert wait_until(lambda: server.app.frames_tracked >= n + 15, 30)
        th.call(server.app.log_pulse, "while unauthenticated")
        c.send({"command": "set_target", "id": "t1", "ref": "x"})
        assert wait_until(lambda: "error" in c.types(), 10)
        assert set(c.types()) == {"hello", "error"}, c.types()  # no pose, targets or pulse
        c.send({"command": "auth", "token": "wrong", "ref": "a0"})
        assert wait_until(lambda: c.types().count("error") == 2, 10)
        assert "pose" not in c.types()
        c.send({"command": "auth", "token": "tok-123", "ref": "a1"})
        assert wait_until(lambda: "pose" in c.types(), 10)
        assert "targets" in c.types() and "ack" in c.types()
    finally:
        c.close()


# ---- the policy itself ------------------------------------------------------------------
def test_host_policy() -> None:
    any_if = DoorPolicy("0.0.0.0", 8080, allowed_names=frozenset({"navpc.local"}))
    assert any_if.host_refusal("192.168.1.20:8080") is None  # an address cannot be rebound
    assert any_if.host_refusal("[::1]:8080") is None
    assert any_if.host_refusal("navpc.local:8080") is None
    assert any_if.host_refusal("NavPC.local.:8080") is None
    assert "--allow-host" in any_if.host_refusal("navpc.evil.example:8080")
    assert "port 80 " in any_if.host_refusal("192.168.1.20")
    one_if = DoorPolicy("192.168.1.20", 443, tls=True)
    assert one_if.host_refusal("192.168.1.20") is None  # https: 443 is implied
    assert one_if.host_refusal("192.168.1.21") is not None
    assert one_if.host_refusal("user@192.168.1.20") is not None
    assert split_host("[::1]:8080", 80) == ("::1", 8080)
    assert split_host("a/b", 80) is None


# ---- the real command, off loopback ------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_demo_on_all_interfaces_exposes_only_the_door_and_authenticated_streams() -> None:
    unity_port, igtl_port = free_port(), free_port()  # 0 means "off" for the streams
    cmd = [sys.executable, "-u", "-m", "navapp.cli", "demo", "--host", "0.0.0.0",
           "--port", "0", "--unity-port", str(unity_port), "--igtl-port", str(igtl_port),
           "--image-scale", "0.25", "--loop-s", "1"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out: list[str] = []
    threading.Thread(target=lambda: out.extend(proc.stdout), daemon=True).start()
    try:
        assert wait_until(lambda: any("OpenIGTLink" in line for line in out), 90), out
        text = "".join(out)
        url = re.search(r"navapp: open (\S+)", text).group(1)
        port = int(re.search(r":(\d+)/\?token=", url).group(1))
        unity = unity_port
        assert f"Unity stream (JSON lines) on tcp://0.0.0.0:{unity}, token required" in text
        assert f"OpenIGTLink on 127.0.0.1:{igtl_port} (this machine only)" in text
        assert "viser" not in text.lower() and "navapp-scene" not in text
        assert listening_tcp_ports(proc.pid) == {port, unity, igtl_port}
        token = url.split("token=")[1]

        def tracked() -> int:
            req = urllib.request.Request(
                f"http://127.0.0.1:{port}/api/status",
                headers={"Authorization": f"Bearer {token}"},
            )
            with urllib.request.urlopen(req, timeout=10) as r:
                return json.load(r)["frames_tracked"]

        c = LineClient(unity)
        try:
            # The demo renders its clip before the first frame (a minute on a busy machine).
            assert wait_until(lambda: tracked() > 0, 240, 0.5)
            n = tracked()
            assert wait_until(lambda: tracked() >= n + 30, 60, 0.2)
            assert c.types() == ["hello"], c.types()
        finally:
            c.close()
    finally:
        proc.terminate()
        proc.wait(20)


def test_link_on_all_interfaces_names_the_lan_address() -> None:
    """Bound to all interfaces, the printed link and QR code carry an address a tablet can
    open (not 127.0.0.1, which is the tablet itself), when the machine has one."""
    from navapp.netaddr import _interface_addresses, lan_address

    lan = lan_address()
    others = [a for a in _interface_addresses() if not ipaddress.ip_address(a).is_loopback]
    if others:  # an interface with a LAN address: it is found
        assert lan is not None
    if lan is not None:
        assert not ipaddress.ip_address(lan).is_loopback
        server = Server.__new__(Server)
        server.host, server.port, server.tls, server.token = "0.0.0.0", 8080, None, "t"
        assert server.url == f"http://{lan}:8080/?token=t"
