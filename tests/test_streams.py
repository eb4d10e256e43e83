"""The streams of issue 5: Unity frame conversion, the C# mirror of the schema, commands,
fan-out limits, and the live demo feeding JSON-lines and pyigtl clients at tracking rate.

Everything talks to 127.0.0.1 only; the live tests share one simulated app.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import re
import socket
import subprocess
import sys
import threading
import time
import typing
import urllib.request
from pathlib import Path

import numpy as np
import pyigtl
import pytest
import trimesh

from navapp.geometry import make_T, so3_exp
from navapp.server.launch import demo_app
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.web.server import Server
from navapp.streams import Limits, StreamHub, igtl, unity
from navapp.streams.export import write_slicer_obj
from navapp.streams.fanout import StreamServer

ROOT = Path(__file__).resolve().parents[1]
S = math.sqrt(0.5)


# ---- Unity conversion: hand-worked values ------------------------------------------------
def unity_rotate(q: dict, v: np.ndarray) -> np.ndarray:
    """Unity's ``Quaternion * Vector3`` (UnityCsReference Quaternion.cs), term by term."""
    x, y, z, w = q["x"] * 2, q["y"] * 2, q["z"] * 2, q["w"]
    xx, yy, zz = q["x"] * x, q["y"] * y, q["z"] * z
    xy, xz, yz = q["x"] * y, q["x"] * z, q["y"] * z
    wx, wy, wz = w * x, w * y, w * z
    return np.array(
        [
            (1 - (yy + zz)) * v[0] + (xy - wz) * v[1] + (xz + wy) * v[2],
            (xy + wz) * v[0] + (1 - (xx + zz)) * v[1] + (yz - wx) * v[2],
            (xz - wy) * v[0] + (yz + wx) * v[1] + (1 - (xx + yy)) * v[2],
        ]
    )


def unity_multiply(a: dict, b: dict) -> dict:
    """Unity's ``Quaternion * Quaternion`` (Hamilton product, x y z w fields)."""
    return {
        "x": a["w"] * b["x"] + a["x"] * b["w"] + a["y"] * b["z"] - a["z"] * b["y"],
        "y": a["w"] * b["y"] + a["y"] * b["w"] + a["z"] * b["x"] - a["x"] * b["z"],
        "z": a["w"] * b["z"] + a["z"] * b["w"] + a["x"] * b["y"] - a["y"] * b["x"],
        "w": a["w"] * b["w"] - a["x"] * b["x"] - a["y"] * b["y"] - a["z"] * b["z"],
    }


def angle_axis(deg: float, axis: tuple[float, float, float]) -> dict:
    """Unity's ``Quaternion.AngleAxis``."""
    h = math.radians(deg) / 2
    return {"x": axis[0] * math.sin(h), "y": axis[1] * math.sin(h), "z": axis[2] * math.sin(h),
            "w": math.cos(h)}  # fmt: skip


def d(v: object) -> dict:
    return unity.plain(v)


def close(a: dict, b: dict, tol: float = 1e-7) -> bool:
    return all(abs(a[k] - b[k]) <= tol for k in b)


def test_points_swap_y_and_z() -> None:
    # Head frame RAS: 10 cm right, 20 cm forward (nose), 30 cm up.
    assert d(unity.vec_to_unity(np.array([0.1, 0.2, 0.3]))) == {"x": 0.1, "y": 0.3, "z": 0.2}
    # navapp up (+z) is Unity up (+y); navapp forward (+y) is Unity forward (+z).
    assert d(unity.vec_to_unity(np.array([0.0, 0.0, 1.0]))) == {"x": 0.0, "y": 1.0, "z": 0.0}
    assert d(unity.vec_to_unity(np.array([0.0, 1.0, 0.0]))) == {"x": 0.0, "y": 0.0, "z": 1.0}


def test_rotations_against_hand_worked_quaternions() -> None:
    # Turn left 90 deg about up (right-handed about navapp +z: the right ear swings to the
    # front). In Unity (left-handed, positive = clockwise seen from above) that is -90 about
    # +y: AngleAxis(-90, up) = (0, -sin 45, 0, cos 45).
    q = d(unity.rotation_to_unity(so3_exp(np.array([0, 0, math.pi / 2]))))
    assert close(q, {"x": 0.0, "y": -S, "z": 0.0, "w": S})
    assert close(q, angle_axis(-90, (0, 1, 0)))
    right = np.array([1.0, 0, 0])
    assert np.allclose(unity_rotate(q, right), [0, 0, 1], atol=1e-6)  # right -> forward
    # Nose up 90 deg (about navapp +x, right-handed): Unity -90 about +x, forward -> up.
    q = d(unity.rotation_to_unity(so3_exp(np.array([math.pi / 2, 0, 0]))))
    assert close(q, {"x": -S, "y": 0.0, "z": 0.0, "w": S})
    assert np.allclose(unity_rotate(q, np.array([0, 0, 1.0])), [0, 1, 0], atol=1e-6)
    # Tilt to the right ear 90 deg (about navapp +y, the nose): Unity -90 about +z, up -> right.
    q = d(unity.rotation_to_unity(so3_exp(np.array([0, math.pi / 2, 0]))))
    assert close(q, {"x": 0.0, "y": 0.0, "z": -S, "w": S})
    assert np.allclose(unity_rotate(q, np.array([0, 1.0, 0])), [1, 0, 0], atol=1e-6)
    # Quaternion order: w last, and the identity is (0, 0, 0, 1).
    assert d(unity.rotation_to_unity(np.eye(3))) == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def test_poses_move_points_like_unity_does() -> None:
    rng = np.random.default_rng(5)
    C = unity.C_UNITY
    assert np.linalg.det(C) == -1  # a reflection: right-handed becomes left-handed
    for _ in range(20):
        T_ab = make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3))
        T_bc = make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3))
        p_c = rng.normal(size=3)
        pos_ab, q_ab = d(unity.vec_to_unity(T_ab[:3, 3])), d(unity.rotation_to_unity(T_ab[:3, :3]))
        pos_bc, q_bc = d(unity.vec_to_unity(T_bc[:3, 3])), d(unity.rotation_to_unity(T_bc[:3, :3]))
        # A Unity child (c in b) under a parent (b in a): world = parent.rot * local + parent.pos.
        p_u = np.array([v for v in d(unity.vec_to_unity(p_c)).values()])
        in_b = unity_rotate(q_bc, p_u) + np.array(list(pos_bc.values()))
        in_a = unity_rotate(q_ab, in_b) + np.array(list(pos_ab.values()))
        expected = C @ (T_ab @ T_bc @ np.append(p_c, 1.0))[:3]
        assert np.allclose(in_a, expected, atol=1e-6)
        # Rotations compose in the same order in Unity (parent * child).
        q_ac = d(unity.rotation_to_unity((T_ab @ T_bc)[:3, :3]))
        prod = unity_multiply(q_ab, q_bc)
        sign = 1.0 if prod["w"] * q_ac["w"] >= 0 else -1.0
        assert close({k: sign * v for k, v in prod.items()}, q_ac, 1e-6)
        # And back.
        assert np.allclose(unity.T_from_unity(pos_ab, q_ab), T_ab, atol=1e-6)


def test_registration_with_scale_is_unity_trs() -> None:
    T = make_T(so3_exp(np.array([0.2, -0.1, 0.3])), [0.01, 0.02, -0.03])
    T[:3, :3] = T[:3, :3] @ np.diag([1.1, 0.9, 1.05])  # [R diag(s) | t], as registration fits
    trs = d(unity.scaled_pose(T))
    assert close(trs["scale"], {"x": 1.1, "y": 1.05, "z": 0.9}, 1e-6)  # MRI (x, z, y)
    for v_mri in np.random.default_rng(1).normal(size=(5, 3)) * 0.05:
        local = unity.C_UNITY @ v_mri * np.array(list(trs["scale"].values()))
        world = unity_rotate(trs["rotation"], local) + np.array(list(trs["position"].values()))
        assert np.allclose(world, unity.C_UNITY @ (T[:3, :3] @ v_mri + T[:3, 3]), atol=1e-6)


def test_meshes_keep_outward_front_faces_in_unity() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    v, f = unity.mesh_to_unity(sphere.vertices, sphere.faces)
    assert np.allclose(v, sphere.vertices @ unity.C_UNITY.T)
    # Unity: a triangle's numeric cross (b - a) x (c - a) points to the side it faces.
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    assert np.all(np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c) > 0)
    m = unity.mesh_file("s", sphere.vertices, sphere.faces)
    assert len(m.vertices) == 3 * len(v) and len(m.triangles) == 3 * len(f)


def test_slicer_mesh_is_lps_millimetres(tmp_path: Path) -> None:
    write_slicer_obj(tmp_path / "t.obj", np.array([[0.01, 0.02, 0.03]]), np.zeros((0, 3), int))
    lines = (tmp_path / "t.obj").read_text().splitlines()
    assert lines[0] == "# SPACE=LPS" and lines[2] == "v -10.0000 -20.0000 30.0000"


# ---- the C# mirror ----------------------------------------------------------------------
CS_TYPES = {float: {"float", "double"}, int: {"int", "long"}, bool: {"bool"}, str: {"string"}}


def cs_classes(path: Path) -> dict[str, list[tuple[str, str]]]:
    text = re.sub(r"//[^\n]*", "", path.read_text())
    out = {}
    for m in re.finditer(r"public class (\w+)\s*\{(.*?)\n    \}", text, re.S):
        out[m.group(1)] = re.findall(r"public ([\w\[\]]+) @?(\w+);", m.group(2))
    return out


def expected_cs_type(hint: object) -> set[str]:
    if hint is unity.Vec3:
        return {"Vector3"}
    if hint is unity.Quat:
        return {"Quaternion"}
    if typing.get_origin(hint) is list:
        (item,) = typing.get_args(hint)
        return {f"{t}[]" for t in expected_cs_type(item)}
    if hint in CS_TYPES:
        return CS_TYPES[hint]
    return {hint.__name__}


def test_csharp_classes_match_the_python_schema() -> None:
    cs = cs_classes(ROOT / "unity" / "NavappMessages.cs")
    for cls in unity.SCHEMA_CLASSES:
        if cls in (unity.Vec3, unity.Quat):
            continue  # Unity's own Vector3 and Quaternion
        assert cls.__name__ in cs, f"NavappMessages.cs: class {cls.__name__} missing"
        hints = typing.get_type_hints(cls)
        got = cs[cls.__name__]
        assert [n for _, n in got] == list(hints), f"{cls.__name__}: fields differ"
        for (cs_type, name), hint in zip(got, hints.values(), strict=True):
            assert cs_type in expected_cs_type(hint), f"{cls.__name__}.{name}: {cs_type}"
    assert [n for _, n in cs["MessageHeader"]] == ["type", "schema"]
    assert {n for _, n in cs["Command"]} == set(unity.COMMAND_FIELDS)
    client = (ROOT / "unity" / "NavappClient.cs").read_text()
    assert f"SchemaVersion = {unity.SCHEMA};" in client
    assert 'PosePrefix = "{\\"type\\":\\"pose\\"";' in client  # how it spots pose lines
    assert unity.encode(unity.ack("x", "")).startswith(b'{"type":"ack"')  # the C# prefix test


# ---- commands ---------------------------------------------------------------------------
def test_commands_parse_and_bad_lines_say_why() -> None:
    c = unity.parse_command(b'{"command":"set_target","id":"t2","ref":"a","hz":0}')
    assert (c.name, c.target_id, c.ref) == ("set_target", "t2", "a")
    assert unity.parse_command(b'{"command":"set_target","id":""}').target_id is None
    assert unity.parse_command(b'{"command":"log_pulse","label":"MEP"}').label == "MEP"
    assert unity.parse_command(b'{"command":"set_rate","hz":10}').hz == 10.0
    bad = {
        b"hello": "malformed JSON",
        b"[1, 2]": "expected a JSON object",
        b"\xff\xfe": "malformed JSON",
        b'{"command": 3}': "command: expected one of",
        b'{"command": "fly"}': "command: unknown 'fly'",
        b'{"command": "set_target", "id": 5}': "id: expected",
        b'{"command": "set_rate", "hz": "fast"}': "hz: expected a number",
        b'{"command": "set_rate", "hz": -1}': "hz: expected a number",
        b'{"command": "log_pulse", "label": {}}': "label: expected a string",
        b"{" + b" " * 5000 + b"}": "line too long",
    }
    for line, why in bad.items():
        with pytest.raises(unity.CommandError, match=re.escape(why)):
            unity.parse_command(line)


# ---- fan-out limits, on their own ---------------------------------------------------------
def test_fanout_skips_for_rate_and_drops_a_client_that_never_reads() -> None:
    """200 frames offered 10 ms apart on the server's clock (2 s): at most the 50/s
    limit's share is sent to each reader, however busy the machine."""
    limits = Limits(max_hz=50.0, stall_s=0.5, high_water=8192, sndbuf=8192)
    step_s, offered = 0.01, 200
    now = [0.0]

    async def main() -> dict:
        server = await StreamServer("127.0.0.1", 0, limits, clock=lambda: now[0]).start()
        loop = asyncio.get_running_loop()
        stuck = socket.socket()
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stuck.setblocking(False)
        await loop.sock_connect(stuck, ("127.0.0.1", server.port))
        readers = [await asyncio.open_connection("127.0.0.1", server.port) for _ in range(2)]
        for _ in range(1000):  # all three connected before the first frame
            if len(server.clients) == 3:
                break
            await asyncio.sleep(0.01)
        counts = [0, 0]

        async def read(i: int, r: asyncio.StreamReader) -> None:
            while line := await r.readline():
                counts[i] += line.startswith(b"frame")

        tasks = [asyncio.create_task(read(i, r)) for i, (r, _) in enumerate(readers)]
        frame = b"frame" + b"x" * 2000 + b"\n"
        peak = 0
        for k in range(offered):
            now[0] = k * step_s
            server.publish(frame)
            peak = max([peak, *(c.channel.buffered() for c in server.clients.values())])
            await asyncio.sleep(0.01)  # real time too: the stuck client's stall is real
        for _ in range(200):  # the stuck client's drain times out; the readers catch up
            sent = [c.channel.sent for c in server.clients.values()]
            if len(server.clients) == 2 and counts == sent:
                break
            await asyncio.sleep(0.05)
        stats = [c.channel.stats() for c in server.clients.values()]
        out = {"counts": counts, "peak": peak, "dropped": list(server.dropped)}
        out |= {"sent": [st["sent"] for st in stats], "stats": stats}
        out["clients"] = len(server.clients)
        for t in tasks:
            t.cancel()
        stuck.close()
        await server.close()
        return out

    out = asyncio.run(main())
    # GCRA with half a period of tolerance: in a window of W seconds at most W * 50 + 1.5
    # frames go out, and the frame left in the slot may follow after it.
    most = int(50.0 * (offered - 1) * step_s + 2.5)
    for st in out["stats"]:
        assert st["sent"] <= most, out
        assert st["sent"] + st["skipped"] in (offered, offered - 1), out
        assert st["skipped"] >= offered - most - 1, out
    assert out["counts"] == out["sent"], out  # what was written was read, whole
    assert len(out["dropped"]) == 1 and "not reading" in out["dropped"][0], out
    assert out["clients"] == 2
    assert out["peak"] <= limits.high_water + 2 * 2006, out  # bounded, whatever the client


# ---- the live app -----------------------------------------------------------------------
class Live:
    """The demo app (front door included) with its streams and a recorder of every state."""

    LIMITS = Limits(stall_s=1.0, high_water=16384, sndbuf=16384)

    def __init__(self) -> None:
        self.states: dict[int, tuple] = {}
        self.server: Server | None = None
        self.hub: StreamHub | None = None

    async def start(self) -> Live:
        app = demo_app(image_scale=1 / 3, loop_s=1.0)
        self.server = await Server(app, "127.0.0.1", 0).start()
        self.hub = await StreamHub(app, "127.0.0.1", 0, 0, limits=self.LIMITS).start()
        self.app = app
        self._task = asyncio.get_running_loop().create_task(self._record())
        return self

    async def _record(self) -> None:
        box = self.app.states.subscribe()
        while True:
            st = await box.get()
            self.states[st.index] = (
                st.timestamp_s,
                st.T_world_head,
                st.T_world_coil,
                st.T_head_coil,
                st.stim,
                st.T_head_mri,
                st.target_id,
                st.on_target,
            )

    async def close(self) -> None:
        self._task.cancel()
        await self.hub.close()
        await self.server.close()


@pytest.fixture(scope="module")
def live():
    th = AppThread(Live().start)
    lv = th.start(timeout_s=60)
    src = lv.app.source
    # Measure once the clip is rendered: the renderer then exits and frees its core.
    assert src.wait_frames(src.frames_total, 300)  # rendering is slow on a busy machine
    assert wait_until(lambda: lv.app.frames_tracked > 10, 60)
    yield th, lv
    th.stop()


class JsonClient:
    """A Python client of the Unity stream: a reader thread that parses every line."""

    def __init__(self, port: int, *, read: bool = True, rcvbuf: int | None = None) -> None:
        self.sock = socket.socket()
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(("127.0.0.1", port))
        self.port = self.sock.getsockname()[1]
        self.poses: list[tuple[float, dict]] = []
        self.events: list[dict] = []
        self.eof = False
        if read:
            threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        with self.sock.makefile("rb") as f:
            try:
                for line in f:
                    m = json.loads(line)
                    if m["type"] == "pose":
                        self.poses.append((time.monotonic(), m))
                    else:
                        self.events.append(m)
            except OSError:
                pass
        self.eof = True

    def send(self, data: bytes | dict) -> None:
        self.sock.sendall(data if isinstance(data, bytes) else json.dumps(data).encode() + b"\n")

    def count(self, t0: float, t1: float) -> int:
        """Pose lines received between t0 and t1 (this process's monotonic clock)."""
        return sum(t0 <= t < t1 for t, _ in self.poses)

    def event(self, pred, timeout_s: float = 5.0) -> dict | None:
        ok = wait_until(lambda: any(pred(e) for e in self.events), timeout_s, 0.01)
        return next((e for e in self.events if pred(e)), None) if ok else None

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()


class IgtlClients:
    """Real ``pyigtl.OpenIGTLinkClient``s, polled often enough to see every update."""

    def __init__(self, port: int, n: int) -> None:
        self.clients = [pyigtl.OpenIGTLinkClient("127.0.0.1", port) for _ in range(n)]
        self.got: list[list[tuple[float, str, object]]] = [[] for _ in range(n)]
        self._stop = False
        self.thread = threading.Thread(target=self._poll, daemon=True)
        self.thread.start()

    def _poll(self) -> None:
        while not self._stop:
            for i, c in enumerate(self.clients):
                now = time.monotonic()
                self.got[i].extend((now, m.device_name, m) for m in c.get_latest_messages())
            time.sleep(0.004)

    def updates(self, i: int, device: str, t0: float, t1: float) -> list:
        return [m for t, dev, m in self.got[i] if dev == device and t0 <= t < t1]

    def close(self) -> None:
        self._stop = True
        self.thread.join(2)
        for c in self.clients:
            c.stop()


# Clients must get 85% of the frames tracked meanwhile, a count and not a rate, so a
# loaded machine that tracks fewer frames asks for fewer (pyigtl keeps only the newest
# message per device, so a poller starved of CPU loses a few).
SHARE_OF_TRACKED = 0.85


def check_pose_message(m: dict, rec: tuple) -> None:
    """A pose line against the tracker's state of the same frame, after the conversions."""
    _, T_wh, T_wc, T_hc, stim, T_hm, target_id, on_target = rec
    for key, T in (("head", T_wh), ("coil", T_wc)):
        assert m[key]["tracked"] is (T is not None)
        if T is not None:
            got = unity.T_from_unity(m[key]["position"], m[key]["rotation"])
            assert np.allclose(got, T, atol=3e-7, rtol=0), key
    assert m["coil_in_head"]["tracked"] is (T_hc is not None)
    if T_hc is not None:
        got = unity.T_from_unity(m["coil_in_head"]["position"], m["coil_in_head"]["rotation"])
        assert np.allclose(got, T_hc, atol=3e-7, rtol=0)
    assert m["stim"]["valid"] is (stim is not None)
    if stim is not None:
        point, normal = (unity.vec_from_unity(m["stim"][k]) for k in ("point", "normal"))
        assert np.allclose(point, stim.point_head, atol=2e-7, rtol=0)
        assert np.allclose(normal, stim.normal_head, atol=2e-7, rtol=0)
    mri = m["mri_in_head"]
    L = unity.rotation_from_unity(mri["rotation"]) @ np.diag(unity.vec_from_unity(mri["scale"]))
    assert np.allclose(L, T_hm[:3, :3], atol=1e-6)
    assert np.allclose(unity.vec_from_unity(mri["position"]), T_hm[:3, 3], atol=2e-7, rtol=0)
    assert m["target"]["id"] == (target_id or "") and m["on_target"] is bool(on_target)


def nearest(times: np.ndarray, t: float, tol: float = 1e-4) -> int | None:
    """Index of the recorded time closest to ``t`` if within ``tol`` seconds."""
    i = int(np.clip(np.searchsorted(times, t), 1, len(times) - 1))
    j = i if abs(times[i] - t) < abs(times[i - 1] - t) else i - 1
    return j if abs(times[j] - t) <= tol else None


def mm(T: np.ndarray) -> np.ndarray:
    out = np.array(T, float)
    out[:3, 3] *= 1000
    return out


@pytest.mark.slow  # the in-process demo renders its whole clip first
def test_three_clients_each_get_matching_poses_while_bad_clients_do_not_slow_them(live) -> None:
    th, lv = live
    hub, app = lv.hub, lv.app
    good = [JsonClient(hub.unity.port) for _ in range(3)]
    igc = IgtlClients(hub.igtl.port, 3)
    stuck = JsonClient(hub.unity.port, read=False, rcvbuf=4096)
    stuck_igtl = JsonClient(hub.igtl.port, read=False, rcvbuf=4096)
    garbage = JsonClient(hub.unity.port)
    bad_igtl = socket.create_connection(("127.0.0.1", hub.igtl.port))
    bad_igtl.sendall(b"this is not OpenIGTLink, just text that is long enough for a header")
    # A client sending a valid message (pyigtl's own STRING) is read and ignored.
    igc.clients[0].send_message(pyigtl.StringMessage("hi", device_name="Hello"), wait=False)
    junk = [b"not json\n", b"[1, 2]\n", b'{"command": "fly"}\n', b"\xff\xfe\n",
            b'{"command": "set_rate", "hz": "fast"}\n', b"x" * 6000 + b"\n"]  # fmt: skip
    peak: list[int] = []

    def sample() -> None:
        stats = th.call(hub.stats)
        peak.append(
            max([0, *(c["buffered"] for s in ("unity", "igtl") for c in stats[s]["clients"])])
        )

    try:
        time.sleep(1.0)  # connect, hello, first frames
        t0, n0 = time.monotonic(), app.frames_tracked
        while time.monotonic() - t0 < 4.0:
            for line in junk:
                garbage.send(line)
            sample()
            time.sleep(0.1)
        t1, n1 = time.monotonic(), app.frames_tracked
        need = SHARE_OF_TRACKED * (n1 - n0)
        json_counts = [c.count(t0, t1) for c in good]
        igtl_counts = [len(igc.updates(i, "HeadToTracker", t0, t1)) for i in range(3)]
        msg = f"tracked {n1 - n0}, json {json_counts}, igtl {igtl_counts}"
        assert n1 > n0 and all(n >= need for n in json_counts + igtl_counts), msg
        # Every pose matches the tracker's state of its frame (Unity conversion undone).
        states = lv.states.copy()
        for c in good:
            assert [m["seq"] for _, m in c.poses] == sorted({m["seq"] for _, m in c.poses})
            checked = 0
            for _, m in c.poses:
                rec = states.get(m["frame"])  # the recorder, too, may skip under load
                if rec is not None:
                    check_pose_message(m, rec)
                    checked += 1
            assert checked >= 0.5 * len(c.poses) > 0
        # OpenIGTLink: millimetres, capture time as the timestamp, no pose while untracked.
        recs = sorted(lv.states.copy().values(), key=lambda r: r[0])
        times = np.array([app.clock.unix(r[0]) for r in recs])
        names = {"HeadToTracker": 1, "CoilToTracker": 2, "CoilToHead": 3, "MriToHead": 5}
        checked = 0
        for i in range(3):
            for _, dev, m in igc.got[i]:
                k = nearest(times, m.timestamp)
                if dev not in names or k is None:
                    continue
                T = recs[k][names[dev]]
                assert T is not None, f"{dev} sent while untracked"
                assert np.allclose(m.matrix, mm(T), atol=1e-3, rtol=0), dev
                checked += 1
        assert checked > 3 * 4 * 25
        status = [m.string for _, dev, m in igc.got[1] if dev == "TrackingStatus"]
        assert status and status[0].startswith("HeadToTracker=")
        # The bad clients: errors back, connection kept; the stuck ones dropped, bounded.
        errors = [e["error"] for e in garbage.events if e["type"] == "error"]
        assert len(errors) >= 30 and not garbage.eof and garbage.count(t0, t1) >= need
        for why in ("malformed JSON", "expected a JSON object", "command: unknown", "hz:"):
            assert any(e.startswith(why) for e in errors), why
        assert any(e.startswith("line too long") for e in errors)
        assert wait_until(lambda: len(hub.unity.dropped) >= 1 and len(hub.igtl.dropped) >= 1, 10)
        assert f":{stuck.port}: not reading" in " ".join(hub.unity.dropped)
        assert f":{stuck_igtl.port}: not reading" in " ".join(hub.igtl.dropped)
        assert max(peak) <= Live.LIMITS.high_water + 64 * 1024, peak
        bad_igtl.settimeout(5)
        while bad_igtl.recv(4096):  # the TrackingStatus greeting, then EOF: not OpenIGTLink
            pass
    finally:
        for c in [*good, stuck, stuck_igtl, garbage]:
            c.close()
        bad_igtl.close()
        igc.close()


@pytest.mark.slow  # the in-process demo renders its whole clip first
def test_commands_set_target_log_pulse_and_rate(live) -> None:
    th, lv = live
    hub, app = lv.hub, lv.app
    a, b = JsonClient(hub.unity.port), JsonClient(hub.unity.port)
    igc = IgtlClients(hub.igtl.port, 1)
    try:
        hello = a.event(lambda e: e["type"] == "hello")
        assert hello["schema"] == unity.SCHEMA and hello["bodies"] == ["head", "coil"]
        targets = a.event(lambda e: e["type"] == "targets")
        ids = [t["id"] for t in targets["targets"]]
        assert len(ids) >= 2
        a.send({"command": "set_target", "id": ids[1], "ref": "r1"})
        ack = a.event(lambda e: e["type"] == "ack" and e["ref"] == "r1")
        assert ack["detail"] == ids[1] and th.call(lambda: app.active_id) == ids[1]
        assert b.event(lambda e: e["type"] == "targets" and e["active"] == ids[1])
        assert wait_until(lambda: a.poses and a.poses[-1][1]["target"]["id"] == ids[1], 5)
        a.send({"command": "set_target", "id": "t999", "ref": "r2"})
        err = a.event(lambda e: e["type"] == "error" and e["ref"] == "r2")
        assert "unknown target id 't999'" in err["error"] and err["command"] == "set_target"
        n = th.call(lambda: len(app.pulses))
        a.send({"command": "log_pulse", "label": "MEP 1", "ref": "r3"})
        assert a.event(lambda e: e["type"] == "ack" and e["ref"] == "r3")["detail"] == (
            f"pulse {n + 1}"
        )
        pulse = b.event(lambda e: e["type"] == "pulse" and e["label"] == "MEP 1")
        assert pulse["seq"] == n + 1 and pulse["target"]["id"] == ids[1]
        assert wait_until(
            lambda: any(dev == "Pulse" and "MEP 1" in m.string for _, dev, m in igc.got[0]), 5
        )
        a.send({"command": "set_rate", "hz": 10, "ref": "r4"})
        assert a.event(lambda e: e["type"] == "ack" and e["ref"] == "r4")
        time.sleep(0.5)
        t0, n0 = time.monotonic(), th.call(lambda: app.frames_tracked)
        time.sleep(2.0)
        t1, n1 = time.monotonic(), th.call(lambda: app.frames_tracked)
        # The limit itself is counted against a known clock in the fan-out test above;
        # here: the server paces a at 10/s and b at the tracking rate, and b, not a,
        # gets every tracked frame (a few lost to jitter).
        rates = {
            c["name"].rsplit(":", 1)[-1]: c["rate_hz"]
            for c in th.call(hub.stats)["unity"]["clients"]
        }
        assert rates[str(a.port)] == 10.0 and rates[str(b.port)] == Live.LIMITS.max_hz, rates
        got_a, got_b = a.count(t0, t1), b.count(t0, t1)
        assert 0 < got_a <= got_b and got_b >= 0.8 * (n1 - n0), (got_a, got_b, n1 - n0)
    finally:
        th.call(app.set_active, "t1")
        a.close()
        b.close()
        igc.close()


@pytest.mark.slow  # the in-process demo renders its whole clip first
def test_a_port_in_use_turns_that_stream_off_not_the_app(live) -> None:
    th, lv = live

    async def second() -> tuple:
        hub = await StreamHub(lv.app, "127.0.0.1", lv.hub.unity.port, 0).start()
        out = hub.unity, hub.igtl is not None, hub.banner()
        await hub.close()
        return out

    unity_server, igtl_on, banner = th.call(second)
    assert unity_server is None and igtl_on
    assert f"Unity stream: cannot listen on 127.0.0.1:{lv.hub.unity.port}" in banner[-1]
    assert lv.app.frames_tracked > 0


# ---- the command line -------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # a navapp demo subprocess
def test_navapp_demo_serves_both_streams() -> None:
    port, uport, iport = free_port(), free_port(), free_port()
    cmd = [sys.executable, "-m", "navapp.cli", "demo", "--host", "127.0.0.1", "--port",
           str(port), "--unity-port", str(uport), "--igtl-port", str(iport),
           "--image-scale", "0.33", "--loop-s", "0.5"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    clients: list = []
    try:
        assert wait_until(lambda: any("OpenIGTLink on" in x for x in lines), 60), lines
        assert any(f"Unity stream (JSON lines) on tcp://127.0.0.1:{uport}" in x for x in lines)

        def status() -> dict:
            url = f"http://127.0.0.1:{port}/api/status"
            with urllib.request.urlopen(url, timeout=5) as r:
                return json.loads(r.read())

        def tracked() -> int:
            return status()["frames_tracked"]

        def rendered() -> bool:  # the clip is complete: its renderer has exited
            n, total = status()["cameras"]["cam0"]["source"]["clip_frames"].split("/")
            return n == total

        jc, igc = JsonClient(uport), IgtlClients(iport, 1)
        clients = [jc, igc]
        assert wait_until(lambda: tracked() > 10 and rendered(), 60)
        time.sleep(0.5)
        t0, n0 = time.monotonic(), tracked()
        time.sleep(3.0)
        t1, n1 = time.monotonic(), tracked()
        assert n1 > n0, "the demo is not tracking"
        got = [jc.count(t0, t1), len(igc.updates(0, "HeadToTracker", t0, t1))]
        assert all(n >= SHARE_OF_TRACKED * (n1 - n0) for n in got), (n1 - n0, got)
        # The two streams agree on the head pose of the same instant.
        poses = [m for _, m in jc.poses]
        times = np.array([m["time_unix"] for m in poses])
        same = 0
        for m in igc.updates(0, "HeadToTracker", 0, t1):
            k = nearest(times, m.timestamp)
            j = None if k is None else poses[k]
            if j is not None and j["head"]["tracked"]:
                T = unity.T_from_unity(j["head"]["position"], j["head"]["rotation"])
                assert np.allclose(m.matrix, mm(T), atol=1e-3, rtol=0)
                same += 1
        assert same >= 50
    finally:
        for c in clients:
            c.close()
        proc.terminate()
        proc.wait(120)  # a clean stop, however long a loaded machine takes (it took > 10 s)
    assert proc.returncode == 0, lines[-5:]


def test_igtl_frame_skips_untracked_bodies() -> None:
    live = {"HeadToTracker": np.eye(4), "MriToHead": np.eye(4)}
    assert igtl.status_text(live).split() == [
        "HeadToTracker=OK", "CoilToTracker=MISSING", "CoilToHead=MISSING",
        "StimPointToHead=MISSING", "TargetToHead=MISSING", "MriToHead=OK"]  # fmt: skip
    blob = igtl.pack_frame(live, 1.7e9)
    assert len(blob) == 2 * (58 + 48) and blob[2:11] == b"TRANSFORM"
