"""Assembling and running the service for `navapp demo` and `navapp run`."""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import signal
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from navapp.anatomy import Anatomy
from navapp.geometry import transform_points
from navapp.server.app import NavApp
from navapp.server.web import Server, new_token, self_signed_context
from navapp.streams import StreamHub
from navapp.targeting import OnTargetMonitor, OnTargetThresholds, Target

DEMO_TARGETS = ("C3", "F3")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def demo_app(
    *,
    seed: int = 1,
    image_scale: float = 0.5,
    loop_s: float = 12.0,
    preset: str = "paper",
    session_dir: str | Path | None = None,
) -> NavApp:
    """The simulated rig with the pointer registration done and the simulator's targets."""
    from navapp.cameras.synthetic_source import SimLoopSource, simulated_registration

    source = SimLoopSource(preset, seed, image_scale=image_scale, loop_s=loop_s)
    source.start()
    anatomy = Anatomy.load_template()
    icp, fids = simulated_registration(source.scene, anatomy)
    app = NavApp(
        source,
        anatomy,
        T_head_mri=icp.T_head_mri,
        session_dir=session_dir or tempfile.mkdtemp(prefix="navapp-session-"),
    )
    st = app.session.state
    # A restarted session keeps what it had; one whose records were cut off or emptied is
    # not a fresh folder to seed.
    if not (st.restored or st.lost):
        app.registration.fiducials_head = dict(fids)
        app.set_registration(icp.T_head_mri, icp.rms_mm, "simulated pointer (done)")
        # The targets the simulated operator holds the coil on, with its axis and handle.
        for name, T_head_coil in source.scene.coil_targets_head().items():
            target = target_from_coil_pose(anatomy, T_head_coil, icp.T_head_mri, name)
            if target is not None:
                app._add(target)
        app.set_active(next(iter(app.targets), None))
    # The simulated head is an ellipsoid that the template scalp fits to ~2 mm only, so the
    # coil resting on it sits up to ~3 mm "inside" the registered scalp: widen the gap band.
    app.navigator.monitor = OnTargetMonitor(
        OnTargetThresholds(gap_on_mm=(-4.0, 4.0), gap_off_mm=(-6.0, 6.0))
    )
    return app


def target_from_coil_pose(
    anatomy: Anatomy, T_head_coil: np.ndarray, T_head_mri: np.ndarray, name: str
) -> Target | None:
    """The target a coil pose stimulates: its cortex point, with the pose's own axis and
    handle (so holding the coil there is on target), in the MRI frame."""
    stim = anatomy.stimulation_point(T_head_coil, T_head_mri)
    if stim is None or not stim.hit:
        return None
    A = np.linalg.inv(T_head_mri)
    L = A[:3, :3]

    def unit(v: np.ndarray) -> np.ndarray:
        return v / np.linalg.norm(v)

    axis = unit(L @ T_head_coil[:3, 2])
    handle = L @ T_head_coil[:3, 0]
    handle = unit(handle - (handle @ axis) * axis)
    normal = unit(T_head_mri[:3, :3].T @ stim.normal_head)
    point = transform_points(A, stim.point_head)
    entry = transform_points(A, T_head_coil[:3, 3])
    return Target(name, point, entry, axis, handle, normal, "coil pose")


async def serve_forever(server: Server, banner: str, streams: StreamHub | None = None) -> None:
    await server.start()
    if streams is not None:
        await streams.start()
    print(banner)
    for problem in server.app.session.state.problems:  # a damaged journal, said once
        print(f"navapp: session: {problem}", file=sys.stderr, flush=True)
    st, folder = server.app.session.state, server.app.session.folder
    if folder is not None:
        print(f"navapp: session {folder}: {len(st.targets)} targets, {len(st.pulses)} pulses")
    print(f"navapp: open {server.url}", flush=True)
    for line in streams.banner() if streams is not None else []:
        print(line, flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        if streams is not None:
            await streams.close()
        await server.close()


def make_server(
    app: NavApp,
    host: str,
    port: int,
    tls: bool,
    cert_dir: Path,
    device_calibrations: dict[str, str] | None = None,
) -> Server:
    """Localhost needs no token; any other interface does (printed in the URL)."""
    token = None if is_loopback(host) else new_token()
    ctx = self_signed_context(cert_dir, host) if tls else None
    return Server(app, host, port, token=token, tls=ctx, device_calibrations=device_calibrations)


def run_demo(
    host: str,
    port: int,
    tls: bool = False,
    unity_port: int | None = None,
    igtl_port: int | None = None,
    **kw: Any,
) -> int:
    app = demo_app(**kw)
    server = make_server(app, host, port, tls, Path.home() / ".navapp")
    streams = StreamHub.for_server(server, unity_port, igtl_port)
    cams = ", ".join(f"{c.name} {c.width}x{c.height}" for c in app.rig.cameras)
    banner = f"navapp demo: simulated rig ({cams}) at {app.source.fps:.0f} fps"
    asyncio.run(serve_forever(server, banner, streams))
    return 0


def load_site(path: Path) -> tuple[Any, list, dict]:
    """``site.toml``: ``rig = "rig.json"``, ``[[cameras]]`` (name, device, width, height,
    fps, fourcc), optional ``[session] dir``, ``[registration] file`` and ``[[devices]]``
    (name, calibration: a browser camera's calibration file)."""
    import tomllib

    from navapp.cameras.webcam import WebcamSpec
    from navapp.config import RigError, load_rig

    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise RigError(f"{path}: cannot read ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise RigError(f"{path}: not valid TOML ({e})") from None
    if "rig" not in data:
        raise RigError(f"{path}: rig: missing (the path of rig.json)")
    rig = load_rig(path.parent / str(data["rig"]))
    specs = []
    for i, c in enumerate(data.get("cameras", [])):
        where = f"{path}: cameras[{i}]"
        try:
            model = rig.camera(str(c["name"]))
        except KeyError:
            raise RigError(f"{where}.name: not a camera of the rig") from None
        specs.append(
            WebcamSpec(
                model.name,
                c.get("device", i),
                int(c.get("width", model.width)),
                int(c.get("height", model.height)),
                float(c.get("fps", 30.0)),
                c.get("fourcc", "MJPG") or None,
            )
        )
    if not specs:
        raise RigError(f"{path}: cameras: at least one [[cameras]] entry is needed")
    return rig, specs, data


def run_site(
    config: Path,
    host: str,
    port: int,
    tls: bool = False,
    unity_port: int | None = None,
    igtl_port: int | None = None,
) -> int:
    from navapp.calibration.intrinsics import CalibrationError, load_intrinsics
    from navapp.cameras.webcam import WebcamSource
    from navapp.config import RigError
    from navapp.navigation import load_registration

    rig, specs, data = load_site(config)
    reg = data.get("registration", {}).get("file")
    T_head_mri = load_registration(config.parent / reg) if reg else None
    session = data.get("session", {}).get("dir")
    devices = {}
    for i, d in enumerate(data.get("devices", [])):
        if not isinstance(d, dict) or "name" not in d or "calibration" not in d:
            raise RigError(f"{config}: devices[{i}]: expected name and calibration")
        devices[str(d["name"])] = str(config.parent / str(d["calibration"]))
        try:  # fail here, with the file named, rather than when the server starts
            load_intrinsics(devices[str(d["name"])])
        except CalibrationError as e:
            raise RigError(f"{config}: devices[{i}].calibration: {e}") from None
    # The session folder keeps copies of the calibration (and registration) files named here.
    rig_files = [*devices.values(), *([config.parent / reg] if reg else [])]
    app = NavApp(
        WebcamSource(rig, specs),
        Anatomy.load_template(),
        T_head_mri=T_head_mri,
        session_dir=(config.parent / session) if session else None,
        rig_files=rig_files,
    )
    server = make_server(app, host, port, tls, config.parent / ".navapp", devices)
    streams = StreamHub.for_server(server, unity_port, igtl_port)
    banner = f"navapp run: {len(specs)} webcams from {config}"
    asyncio.run(serve_forever(server, banner, streams))
    return 0
