"""Pulses from a serial trigger box (navapp/lab/triggers.py), with a pseudo-terminal pair
standing in for the device: the test writes bytes on the master side, pyserial reads the
slave's path. Times come from a clock the test sets, so none depends on machine speed."""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading

import numpy as np
import pytest
from test_clock import SetClock
from test_session import StillSource  # a source that never sends a frame

from navapp.anatomy import Anatomy
from navapp.clock import SessionClock
from navapp.config import rig_from_dict
from navapp.geometry import make_T, so3_exp
from navapp.lab import Lab, LabOptions, SerialSettings, SerialTrigger, TriggerError
from navapp.lab.triggers import parse_trigger_byte
from navapp.pose_history import PoseSample
from navapp.server.service.app import NavApp
from navapp.server.service.loop_thread import AppThread, wait_until


class Pty:
    """A pseudo-terminal: ``path`` is the device pyserial opens, ``write`` the box."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        self.path = os.ttyname(self.slave)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):  # closed already: the device was unplugged
                os.close(fd)


class Pulses:
    """What a trigger input delivered, with a wait for the n-th."""

    def __init__(self) -> None:
        self.got: list[tuple[float, str, str]] = []
        self.changed = threading.Condition()

    def __call__(self, time_s: float, source: str, label: str) -> None:
        with self.changed:
            self.got.append((time_s, source, label))
            self.changed.notify_all()

    def wait(self, n: int, timeout_s: float = 10.0) -> list[tuple[float, str, str]]:
        with self.changed:
            self.changed.wait_for(lambda: len(self.got) >= n, timeout_s)
        return list(self.got)


@pytest.fixture
def pty():
    p = Pty()
    yield p
    p.close()


def test_each_trigger_byte_is_a_pulse_at_its_arrival_less_the_latency(pty) -> None:
    mono = SetClock(0.0)
    clock = SessionClock(monotonic=mono)
    pulses = Pulses()
    trig = SerialTrigger(SerialSettings(pty.path, 115200, 0x01, latency_s=0.004), pulses, clock)
    trig.start()
    try:
        assert wait_until(lambda: trig.state == "connected", 10.0)
        for i, t in enumerate((10.0, 10.5, 12.25)):
            mono.t = t  # the clock stands still until the reader has stamped the byte
            pty.write(b"x\x01" if i == 1 else b"\x01")  # "x" is not the trigger byte
            assert len(pulses.wait(i + 1)) == i + 1
        assert [p[0] for p in pulses.got] == pytest.approx([9.996, 10.496, 12.246], abs=1e-9)
        assert {p[1] for p in pulses.got} == {"serial"} and trig.status()["pulses"] == 3
    finally:
        trig.close()


def test_a_line_per_pulse_gives_the_line_as_its_label(pty) -> None:
    mono = SetClock(0.0)
    pulses = Pulses()
    settings = SerialSettings(pty.path, 115200, parse_trigger_byte("line"))
    trig = SerialTrigger(settings, pulses, SessionClock(monotonic=mono))
    trig.start()
    try:
        assert wait_until(lambda: trig.state == "connected", 10.0)
        mono.t = 20.0
        pty.write(b"TMS 1\r\n\x07TMS 2\n")
        (a, b) = pulses.wait(2)
        assert (a[2], b[2]) == ("TMS 1", "TMS 2")  # control characters dropped
        # Stamped at the line's first byte: back from 20.0 by at most the time its bytes
        # took on the line (how far depends on how many bytes one read returned).
        assert all(20.0 - 16 * 10 / 115200 <= p[0] <= 20.0 for p in (a, b))
    finally:
        trig.close()


def test_a_port_that_disappears_is_lost_and_taken_up_again(tmp_path) -> None:
    first, second = Pty(), Pty()
    link = tmp_path / "ttyTRIGGER"  # a stable name, as udev gives a trigger box
    link.symlink_to(first.path)
    pulses = Pulses()
    trig = SerialTrigger(SerialSettings(str(link)), pulses)
    trig.start()
    try:
        assert wait_until(lambda: trig.state == "connected", 10.0)
        first.write(b"\x01")
        pulses.wait(1)
        first.close()  # unplugged
        assert wait_until(lambda: trig.state == "lost", 10.0)
        assert trig.status()["error"]
        link.unlink()
        link.symlink_to(second.path)  # plugged in again
        assert wait_until(lambda: trig.state == "connected", 10.0)
        second.write(b"\x01")
        assert len(pulses.wait(2)) == 2
    finally:
        trig.close()
        second.close()


def test_bad_trigger_options_name_the_option() -> None:
    assert parse_trigger_byte("any") is None and parse_trigger_byte("0x31") == 0x31
    assert parse_trigger_byte("T") == ord("T") and parse_trigger_byte("7") == 7
    with pytest.raises(TriggerError, match=r"--trigger-byte: a byte is 0\.\.255, got 300"):
        parse_trigger_byte("300")
    with pytest.raises(TriggerError, match="--trigger-byte: expected any, line"):
        parse_trigger_byte("pulse")
    with pytest.raises(TriggerError, match="--trigger-baud"):
        SerialSettings("/dev/null", 0)
    with pytest.raises(TriggerError, match=r"--trigger-latency-ms: expected 0\.\.1000, got 1500"):
        SerialSettings("/dev/null", latency_s=1.5)


class QuietSource(StillSource):
    """A camera source that is open and sends no frame: the test scripts the poses."""

    async def frames(self):
        await asyncio.Event().wait()
        yield


def moving_coil(t0: float, n: int = 31, dt: float = 1 / 30) -> list[PoseSample]:
    """The coil sliding 0.2 m/s along x and turning 0.5 rad/s about z, 30 frames a second."""
    return [
        PoseSample(
            t0 + i * dt, make_T(so3_exp([0, 0, 0.5 * i * dt]), [0.2 * i * dt, 0, 0.05]), None
        )
        for i in range(n)
    ]


def test_serial_pulses_are_logged_with_the_pose_at_their_time(pty, tmp_path, rig_dict) -> None:
    """Through the app: the byte's time, less the latency, picks the pose between frames;
    a pulse after the last frame waits for one, then is logged without a pose."""
    mono = SetClock(1000.0)
    clock = SessionClock(monotonic=mono)
    rig = rig_from_dict(rig_dict)
    serial = SerialSettings(pty.path, 115200, None, latency_s=0.010)

    async def main():
        app = NavApp(QuietSource(rig), Anatomy.load_template(), session_dir=tmp_path, clock=clock)
        await app.start()
        lab = Lab(app, LabOptions(serial=serial))
        lab.start()
        return app

    th = AppThread(main)
    app = th.start()
    try:
        for s in moving_coil(100.0):
            th.call(app.remember_pose, s)
        (trig,) = app.lab.triggers
        assert wait_until(lambda: trig.state == "connected", 10.0)
        mono.t = 1000.0 + 100.31  # the pulse: 100.30 s, between frames 9 and 10
        pty.write(b"\x01")
        assert wait_until(lambda: len(app.pulses) == 1, 10.0)
        ev = app.pulses[0]
        assert (ev.source, ev.time_s, ev.trigger_time_s) == ("serial", ev.time_s, ev.time_s)
        assert ev.time_s == pytest.approx(100.30, abs=1e-9)
        expected = make_T(so3_exp([0, 0, 0.5 * 0.30]), [0.2 * 0.30, 0, 0.05])
        assert np.allclose(ev.T_head_coil, expected, atol=1e-9)
        mono.t = 1000.0 + 200.0  # after the last frame: no frame comes, so no pose
        pty.write(b"\x01")
        assert wait_until(lambda: len(app.pulses) == 2, 10.0)
        assert app.pulses[1].T_head_coil is None and app.pulses[1].stim is None
        assert app.pulses[1].trigger_time_s == pytest.approx(199.99)
        status = th.call(app.status_json)["lab"]["triggers"][0]
        assert status | {"where": ""} == {
            "source": "serial",
            "where": "",
            "state": "connected",
            "error": None,
            "pulses": 2,
        }
    finally:
        th.call(app.lab.close)
        th.call(app.stop)
        th.stop()


def test_a_port_that_is_not_there_is_lost_and_the_service_runs_on(tmp_path) -> None:
    trig = SerialTrigger(SerialSettings(str(tmp_path / "ttyNONE")), Pulses())
    trig.start()
    try:
        assert wait_until(lambda: trig.state == "lost", 10.0)
        assert "ttyNONE" in trig.status()["error"]
    finally:
        trig.close()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--trigger-serial", "/dev/ttyACM0", "--trigger-byte", "300"], "a byte is 0..255"),
        (["--trigger-serial", "/dev/ttyACM0", "--trigger-baud", "0"], "--trigger-baud"),
        (["--trigger-lsl", "it's"], "--trigger-lsl: expected a stream name or type"),
    ],
)
def test_bad_lab_options_on_the_command_line_are_one_line(argv, message, capsys) -> None:
    """Refused before the rig or the renderer start: exit status 2, the option named."""
    from navapp.cli import main

    assert main(["run", "--config", "/nonexistent/site.toml", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
