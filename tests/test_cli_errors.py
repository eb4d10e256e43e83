"""A user's mistake on the command line is one line ``error: <file>: <field>: ...`` and exit
status 2, never a traceback: outputs that cannot be written, inputs that are missing or
folders, site.toml fields of the wrong type."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from navapp.cli import main
from tests.conftest import RIG_DICT


def one_error(capsys: pytest.CaptureFixture, argv: list[str]) -> str:
    """Run the CLI in-process; the single stderr line, after checking the exit status."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    return err.rstrip("\n")


@pytest.fixture
def site(tmp_path: Path) -> Path:
    (tmp_path / "rig.json").write_text(json.dumps(RIG_DICT))
    return tmp_path / "site.toml"


def run_site(capsys: pytest.CaptureFixture, site: Path, toml: str) -> str:
    site.write_text(toml)
    return one_error(capsys, ["run", "--config", str(site), "--port", "0"])


CAMERA = '[[cameras]]\nname = "cam0"\n'


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        (CAMERA + 'width = "abc"\n', 'cameras[0].width: expected a whole number of pixels, got '
         "'abc'"),
        (CAMERA + "height = -480\n", "cameras[0].height: expected a positive number of pixels"),
        (CAMERA + 'fps = "x"\n', "cameras[0].fps: expected frames per second, got 'x'"),
        (CAMERA + "fps = true\n", "cameras[0].fps: expected frames per second, got True"),
        (CAMERA + "device = [1]\n", "cameras[0].device: expected a camera index or a device "
         "path, got [1]"),
        (CAMERA + "fourcc = 7\n", "cameras[0].fourcc: expected a four-letter code"),
        ("cameras = [1]\n", "cameras[0]: expected a table, got 1"),
        ('cameras = "cam0"\n', "cameras: expected [[cameras]] tables, got 'cam0'"),
        ("[[cameras]]\nwidth = 640\n", "cameras[0].name: missing (a camera name of the rig)"),
        ('[[cameras]]\nname = "cam9"\n', "cameras[0].name: 'cam9' is not a camera of the rig"),
        ("", "cameras: at least one [[cameras]] entry is needed"),
        ('registration = "reg.json"\n' + CAMERA, "registration: expected a [registration] "
         "table, got 'reg.json'"),
        ("[session]\ndir = 3\n" + CAMERA, "session.dir: expected a path, got 3"),
        ('devices = ["tablet"]\n' + CAMERA, "devices[0]: expected a table, got 'tablet'"),
        ('[[devices]]\nname = "tablet"\n' + CAMERA, "devices[0].calibration: missing"),
    ],
)  # fmt: skip
def test_site_toml_fields_of_the_wrong_type(capsys, site: Path, toml: str, message: str) -> None:
    line = run_site(capsys, site, 'rig = "rig.json"\n' + toml)
    assert line.startswith(f"error: {site}: {message}"), line


def test_site_toml_rig_and_file_mistakes(capsys, site: Path, tmp_path: Path) -> None:
    assert run_site(capsys, site, "rig = 5\n" + CAMERA) == (
        f"error: {site}: rig: expected the path of rig.json, got 5"
    )
    assert run_site(capsys, site, CAMERA) == f"error: {site}: rig: missing (the path of rig.json)"
    (tmp_path / "rigdir").mkdir()
    assert run_site(capsys, site, 'rig = "rigdir"\n' + CAMERA) == (
        f"error: {tmp_path / 'rigdir'}: cannot read (Is a directory)"
    )
    assert run_site(capsys, site, 'rig = "rig.json"\n[[cameras]\n').startswith(
        f"error: {site}: not valid TOML ("
    )
    site.write_bytes(b'rig = "\xff"\n')
    assert one_error(capsys, ["run", "--config", str(site)]) == (
        f"error: {site}: not valid TOML (not UTF-8 text)"
    )
    missing = tmp_path / "nope.toml"
    assert one_error(capsys, ["run", "--config", str(missing)]) == (
        f"error: {missing}: cannot read (No such file or directory)"
    )
    (tmp_path / "taken").write_text("a file, not a folder")
    line = run_site(capsys, site, 'rig = "rig.json"\n[session]\ndir = "taken"\n' + CAMERA)
    assert line == f"error: {tmp_path / 'taken'}: cannot be the session folder (File exists)"


def test_track_output_and_input_mistakes(capsys, tmp_path: Path) -> None:
    out = "/missing/dir/p.jsonl"
    assert one_error(capsys, ["track", str(tmp_path), "--out", out]) == (
        f"error: {out}: cannot write (folder /missing/dir does not exist)"
    )
    assert one_error(capsys, ["track", str(tmp_path), "--out", str(tmp_path)]) == (
        f"error: {tmp_path}: cannot write (is a folder)"
    )
    rec = tmp_path / "nope"
    assert one_error(capsys, ["track", str(rec), "--out", str(tmp_path / "p.jsonl")]) == (
        f"error: {rec}: not a recording folder"
    )
    assert not (tmp_path / "p.jsonl").exists()


def test_other_commands_name_the_output_they_cannot_write(capsys, tmp_path: Path) -> None:
    missing = tmp_path / "missing"
    out = f"{missing}/r.json"
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(RIG_DICT))
    cases = [
        ["register", str(tmp_path), "--out", f"{missing}/reg.json"],
        ["calibrate", "coil-centre", str(tmp_path), "--rig", str(rig), "--out", out],
        ["calibrate", "extrinsics", str(tmp_path), "--out", out],
        ["calibrate", "layout", str(tmp_path), "--body", "head", "--out", out],
        ["bench", "tracking", "--json", f"{missing}/b.json"],
    ]  # fmt: skip
    for argv in cases:
        named = argv[argv.index("--out") + 1] if "--out" in argv else argv[-1]
        assert one_error(capsys, argv) == (
            f"error: {named}: cannot write (folder {missing} does not exist)"
        ), argv
    assert one_error(capsys, ["calibrate", "apply", str(rig), "--rig", str(tmp_path),
                              "--camera", "cam0"]) == (
        f"error: {tmp_path}: cannot read (Is a directory)"
    )  # fmt: skip
    (tmp_path / "taken").write_text("")
    assert one_error(capsys, ["simulate", str(tmp_path / "taken"), "--frames", "1"]) == (
        f"error: {tmp_path / 'taken' / 'truth'}: Not a directory"
    )


def test_export_session_mistakes(capsys, tmp_path: Path) -> None:
    assert one_error(capsys, ["export-session", str(tmp_path)]) == (
        f"error: {tmp_path / 'session.jsonl'}: cannot read (No such file or directory)"
    )
    from navapp.session import Session

    Session(tmp_path / "s").close()
    (tmp_path / "file").write_text("")
    assert one_error(capsys, ["export-session", str(tmp_path / "s"), "--out",
                              str(tmp_path / "file")]) == (
        f"error: {tmp_path / 'file'}: cannot write (File exists)"
    )  # fmt: skip


def test_a_real_process_prints_the_one_line_too(tmp_path: Path) -> None:
    """Not only in-process: the installed entry point, with its own stderr."""
    cmd = [sys.executable, "-m", "navapp.cli", "track", str(tmp_path), "--out", "/missing/p.jsonl"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr == "error: /missing/p.jsonl: cannot write (folder /missing does not exist)\n"


def test_register_mistakes_of_every_kind_are_one_line(capsys, tmp_path: Path) -> None:
    """Errors of three modules (the digitization log, the rig, a registration file): each a
    ``UserError``, each one line from ``cli.main``'s single handler."""
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "rig.json").write_text(json.dumps(RIG_DICT))
    (rec / "frames.csv").write_text("frame,timestamp_s\n0,0.0\n")
    out = str(tmp_path / "reg.json")
    assert one_error(capsys, ["register", str(rec), "--out", out]) == (
        f"error: {rec / 'session.json'}: cannot read (No such file or directory)"
    )
    (rec / "session.json").write_text('{"steps": [{"kind": "pivot", "frames": [3, 1]}]}')
    assert one_error(capsys, ["register", str(rec), "--out", out]) == (
        f"error: {rec / 'session.json'}: steps[0].frames: expected 0 <= first <= last, got [3, 1]"
    )
    (rec / "session.json").write_text('{"steps": [{"kind": "pivot", "frames": [0, 9]}]}')
    assert one_error(capsys, ["register", str(rec), "--out", out, "--pointer", "stylus"]) == (
        f"error: {rec / 'rig.json'}: bodies: no 'stylus' (bodies: head, coil)"
    )
    earlier = tmp_path / "earlier.json"
    earlier.write_text('{"tip_pointer": [0.1, 0.2]}')
    argv = ["register", str(rec), "--out", out, "--tip-from", str(earlier)]
    assert one_error(capsys, argv) == (
        f"error: {earlier}: tip_pointer: expected 3 finite numbers, got shape (2,)"
    )


def test_emg_options_are_checked_before_anything_starts(capsys) -> None:
    assert one_error(capsys, ["demo", "--port", "0", "--mep-window-ms", "50,15"]) == (
        "error: --mep-window-ms: expected 0 <= START < END <= 1000 ms, got '50,15'"
    )
    assert one_error(
        capsys, ["demo", "--port", "0", "--emg-lsl", "amp", "--emg-channel", "-1"]
    ) == ("error: --emg-channel: expected 0 or more, got -1")
    assert one_error(capsys, ["demo", "--port", "0", "--emg-lsl", "type="]) == (
        "error: --emg-lsl: expected an LSL stream name (or type=TYPE)"
    )
