"""Assembling and running the service for `navapp demo` and `navapp run`."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from navapp.anatomy import Anatomy
from navapp.geometry import transform_points
from navapp.lab import Lab, LabOptions
from navapp.lab.emg import EmgInlet, EmgSpec, PulseMeps
from navapp.motor import DEFAULT_MEP, MepSettings
from navapp.netaddr import is_loopback
from navapp.server.service.app import NavApp
from navapp.server.web.server import (
    Server,
    certificate_fingerprint,
    new_token,
    self_signed_context,
)
from navapp.streams import StreamHub
from navapp.targeting import OnTargetThresholds, Target, stimulation_point

DEMO_TARGETS = ("C3", "F3")


def demo_app(
    *,
    seed: int = 1,
    image_scale: float = 0.5,
    loop_s: float = 12.0,
    preset: str = "paper",
    session_dir: str | Path | None = None,
    handheld: bool = False,
) -> NavApp:
    """The simulated rig with the pointer registration done and the simulator's targets;
    ``handheld``: with the simulated handheld's tag body (``navapp demo --device sim``)."""
    from navapp.sim.digitization import simulated_registration
    from navapp.sim.live_source import SimLoopSource

    source = SimLoopSource(preset, seed, image_scale=image_scale, loop_s=loop_s, handheld=handheld)
    source.start()
    anatomy = Anatomy.load_template()
    icp, fids = simulated_registration(source.scene.head, anatomy)
    try:
        app = NavApp(
            source,
            anatomy,
            T_head_mri=icp.T_head_mri,
            session_dir=session_dir or tempfile.mkdtemp(prefix="navapp-session-"),
        )
    except BaseException:  # a session folder that cannot be used: stop the renderer too
        source.close()
        raise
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
    app.navigator.default_thresholds = OnTargetThresholds(
        gap_on_mm=(-4.0, 4.0), gap_off_mm=(-6.0, 6.0)
    )
    return app


def target_from_coil_pose(
    anatomy: Anatomy, T_head_coil: np.ndarray, T_head_mri: np.ndarray, name: str
) -> Target | None:
    """The target a coil pose stimulates: its cortex point, with the pose's own axis and
    handle (so holding the coil there is on target), in the MRI frame."""
    stim = stimulation_point(anatomy, T_head_coil, T_head_mri)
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


def attach_emg(app: NavApp, spec: EmgSpec, settings: MepSettings = DEFAULT_MEP) -> PulseMeps:
    """Read ``spec``'s EMG stream and give every pulse of ``app`` its MEP (``lab/emg.py``)."""
    inlet = EmgInlet(spec, app.clock).start()
    app.emg = inlet
    app.on_stop.append(inlet.close)
    return PulseMeps(app, inlet, settings)


def attach_lab_sim(app: NavApp, seed: int = 1) -> Any:
    """The simulated stimulator and EMG amplifier (``sim/lab.py``) on this app: its pulses
    are logged with ``log_pulse`` (source ``sim``), its EMG is read like a real amplifier's
    (``attach_emg`` on its stream). The hidden hotspot is 8 mm behind the first target's
    cortex point (the simulated operator rests the coil on the targets). Its streams'
    names end in the process id: two demos on one network never read each other's EMG."""
    import os

    from navapp.sim.lab import LabSim, LabSimSpec

    T = app.navigator.T_head_mri
    first = next(iter(app.targets.values()), None)
    near_mri = (
        first.point_mri if first is not None else app.anatomy.eeg_position_mri("C3")
    ) + np.array([0.0, -0.008, 0.0])
    hotspot_mri = app.anatomy.cortex_index.nearest(near_mri[None, :]).point[0]

    async def log() -> Any:
        return app.log_pulse(source="sim")

    def fire() -> Any:
        if app.loop is None or app.loop.is_closed():
            return None
        return asyncio.run_coroutine_threadsafe(log(), app.loop).result(timeout=5.0)

    if app.intensity_pct_mso is None:
        app.set_intensity(60.0)  # as received from the simulated stimulator
    sim = LabSim(
        fire,
        transform_points(T, hotspot_mri),
        lambda: app.intensity_pct_mso,
        clock=app.clock,
        seed=seed,
        spec=LabSimSpec(
            emg_name=f"navapp-sim-emg-{os.getpid()}",
            stimulator_name=f"navapp-sim-stimulator-{os.getpid()}",
        ),
    ).start()
    app.on_stop.append(sim.close)
    return sim


async def serve_forever(
    server: Server, banner: str, streams: StreamHub | None = None, lab: Lab | None = None
) -> None:
    await server.start()
    if streams is not None:
        await streams.start()
    if lab is not None:
        lab.start()
    print(banner)
    for problem in server.app.session.state.problems:  # a damaged journal, said once
        print(f"navapp: session: {problem}", file=sys.stderr, flush=True)
    st, folder = server.app.session.state, server.app.session.folder
    if folder is not None:
        print(f"navapp: session {folder}: {len(st.targets)} targets, {len(st.pulses)} pulses")
    print(f"navapp: open {server.url}", flush=True)
    if server.policy.tls_fingerprint:
        print(
            "navapp: the certificate is self-signed; before accepting it on a tablet, check "
            f"that its SHA-256 fingerprint is {server.policy.tls_fingerprint}",
            flush=True,
        )
    for line in streams.banner() if streams is not None else []:
        print(line, flush=True)
    for line in lab.banner() if lab is not None else []:
        print(line, flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        if lab is not None:
            lab.close()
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
    allow_hosts: tuple[str, ...] = (),
    handheld: Any = None,
) -> Server:
    """Localhost needs no token; any other interface does (printed in the URL)."""
    token = None if is_loopback(host) else new_token()
    ctx = self_signed_context(cert_dir, host) if tls else None
    return Server(
        app,
        host,
        port,
        token=token,
        tls=ctx,
        tls_fingerprint=certificate_fingerprint(cert_dir) if tls else None,
        device_calibrations=device_calibrations,
        allow_hosts=allow_hosts,
        handheld=handheld,
    )


def run_demo(
    host: str,
    port: int,
    tls: bool = False,
    unity_port: int | None = None,
    igtl_port: int | None = None,
    allow_hosts: tuple[str, ...] = (),
    igtl_host: str | None = None,
    lab: LabOptions | None = None,
    device: str | None = None,
    emg: EmgSpec | None = None,
    mep: MepSettings = DEFAULT_MEP,
    lab_sim: bool = False,
    **kw: Any,
) -> int:
    app = demo_app(handheld=device == "sim", **kw)
    if lab_sim:
        sim = attach_lab_sim(app, kw.get("seed", 1))
        emg = emg or EmgSpec(sim.spec.emg_name)
    if emg is not None:
        attach_emg(app, emg, mep)
    handheld = None
    if device == "sim":  # a handheld camera for the device page, without a phone
        from navapp.sim.handheld import HandheldFeed

        handheld = HandheldFeed(seed=kw.get("seed", 1))
    server = make_server(
        app, host, port, tls, Path.home() / ".navapp", allow_hosts=allow_hosts, handheld=handheld
    )
    streams = StreamHub.for_server(server, unity_port, igtl_port, igtl_host)
    cams = ", ".join(f"{c.name} {c.width}x{c.height}" for c in app.rig.cameras)
    banner = f"navapp demo: simulated rig ({cams}) at {app.source.fps:.0f} fps"
    if handheld is not None:
        banner += "\nnavapp demo: simulated handheld on /camera?source=sim&autostart=1"
    asyncio.run(serve_forever(server, banner, streams, _lab(app, lab)))
    return 0


def _lab(app: NavApp, options: LabOptions | None) -> Lab | None:
    """The trigger inputs and LSL outlets asked for, or None (options checked here, before
    the server starts)."""
    if options is None or not options.any:
        return None
    try:
        return Lab(app, options)
    except BaseException:
        app.source.close()  # the demo's renderer too
        raise


_REQUIRED = object()


def _site_field(table: dict, key: str, kinds: Any, what: str, where: str, default: Any = _REQUIRED):
    """``table[key]`` if it is of ``kinds`` (never a bool for a number); otherwise a
    ``RigError`` naming ``<where><key>`` (``where``: ``"site.toml: cameras[0]."``)."""
    from navapp.config import RigError

    if key not in table:
        if default is _REQUIRED:
            raise RigError(f"{where}{key}: missing ({what})")
        return default
    value = table[key]
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        raise RigError(f"{where}{key}: expected {what}, got {value!r:.40}")
    return value


def _site_tables(data: dict, key: str, path: Path) -> list[dict]:
    """``[[key]]`` entries of site.toml, each checked to be a table."""
    from navapp.config import RigError

    entries = data.get(key, [])
    if not isinstance(entries, list):
        raise RigError(f"{path}: {key}: expected [[{key}]] tables, got {entries!r:.40}")
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise RigError(f"{path}: {key}[{i}]: expected a table, got {entry!r:.40}")
    return entries


def _site_table_field(data: dict, table: str, key: str, path: Path) -> str | None:
    """``[table] key = "..."`` of site.toml (a path), or None when the table is absent."""
    from navapp.config import RigError

    section = data.get(table)
    if section is None:
        return None
    if not isinstance(section, dict):
        raise RigError(f"{path}: {table}: expected a [{table}] table, got {section!r:.40}")
    return _site_field(section, key, str, "a path", f"{path}: {table}.", None)


def _webcam_spec(c: dict, i: int, rig: Any, where: str) -> Any:
    """One ``[[cameras]]`` entry as a ``WebcamSpec``; each field checked for its type."""
    from navapp.cameras.webcam import WebcamSpec
    from navapp.config import RigError

    name = _site_field(c, "name", str, "a camera name of the rig", where)
    try:
        model = rig.camera(name)
    except KeyError:
        raise RigError(f"{where}name: {name!r} is not a camera of the rig") from None
    size = {}
    for key, default in (("width", model.width), ("height", model.height)):
        size[key] = _site_field(c, key, int, "a whole number of pixels", where, default)
        if size[key] <= 0:
            raise RigError(f"{where}{key}: expected a positive number of pixels, got {size[key]}")
    fps = _site_field(c, "fps", (int, float), "frames per second", where, 30.0)
    if not 0 < fps < 1000:
        raise RigError(f"{where}fps: expected frames per second (0..1000), got {fps}")
    device = _site_field(c, "device", (int, str), "a camera index or a device path", where, i)
    fourcc = _site_field(c, "fourcc", str, 'a four-letter code such as "MJPG"', where, "MJPG")
    return WebcamSpec(model.name, device, size["width"], size["height"], float(fps), fourcc or None)


def load_site(path: Path) -> tuple[Any, list, dict]:
    """``site.toml``: ``rig = "rig.json"``, ``[[cameras]]`` (name, device, width, height,
    fps, fourcc), optional ``[session] dir``, ``[registration] file`` and ``[[devices]]``
    (name, calibration: a browser camera's calibration file). A field of the wrong type is
    a ``RigError`` naming the file and field."""
    import tomllib

    from navapp.config import RigError, load_rig

    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise RigError(f"{path}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise RigError(f"{path}: not valid TOML (not UTF-8 text)") from None
    except tomllib.TOMLDecodeError as e:
        raise RigError(f"{path}: not valid TOML ({e})") from None
    rig_file = _site_field(data, "rig", str, "the path of rig.json", f"{path}: ")
    rig = load_rig(path.parent / rig_file)
    specs = [
        _webcam_spec(c, i, rig, f"{path}: cameras[{i}].")
        for i, c in enumerate(_site_tables(data, "cameras", path))
    ]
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
    allow_hosts: tuple[str, ...] = (),
    igtl_host: str | None = None,
    lab: LabOptions | None = None,
    emg: EmgSpec | None = None,
    mep: MepSettings = DEFAULT_MEP,
) -> int:
    from navapp.calibration.intrinsics import CalibrationError, load_intrinsics
    from navapp.cameras.webcam import WebcamSource
    from navapp.config import RigError
    from navapp.navigation import load_registration

    rig, specs, data = load_site(config)
    reg = _site_table_field(data, "registration", "file", config)
    T_head_mri = load_registration(config.parent / reg) if reg else None
    session = _site_table_field(data, "session", "dir", config)
    devices = {}
    for i, d in enumerate(_site_tables(data, "devices", config)):
        where = f"{config}: devices[{i}]."
        name = _site_field(d, "name", str, "the browser camera's name", where)
        calibration = _site_field(d, "calibration", str, "a calibration file", where)
        devices[name] = str(config.parent / calibration)
        try:  # fail here, with the file named, rather than when the server starts
            load_intrinsics(devices[name])
        except CalibrationError as e:
            raise RigError(f"{where}calibration: {e}") from None
    # The session folder keeps copies of the calibration (and registration) files named here.
    rig_files = [*devices.values(), *([config.parent / reg] if reg else [])]
    app = NavApp(
        WebcamSource(rig, specs),
        Anatomy.load_template(),
        T_head_mri=T_head_mri,
        session_dir=(config.parent / session) if session else None,
        rig_files=rig_files,
    )
    if emg is not None:
        attach_emg(app, emg, mep)
    server = make_server(app, host, port, tls, config.parent / ".navapp", devices, allow_hosts)
    streams = StreamHub.for_server(server, unity_port, igtl_port, igtl_host)
    banner = f"navapp run: {len(specs)} webcams from {config}"
    asyncio.run(serve_forever(server, banner, streams, _lab(app, lab)))
    return 0
