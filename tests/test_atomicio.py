"""The one atomic writer: a failed write never leaves half a file under the final name."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from navapp import atomicio
from tests.conftest import RIG_DICT

LIMIT_BYTES = 256  # RLIMIT_FSIZE of the child: any longer write fails with EFBIG


def file_limit() -> None:
    """In the child: writes past LIMIT_BYTES fail (a full disk, for real) instead of SIGXFSZ."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT_BYTES, LIMIT_BYTES))


def run_limited(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, preexec_fn=file_limit,
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def no_temp_files(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if p.name.endswith(".tmp")]


def test_replaces_the_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "out.json"
    path.write_text("old")
    assert atomicio.write_text(path, "new ü\n") == path
    assert path.read_bytes() == "new ü\n".encode()
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # as a plain open() makes it
    assert no_temp_files(tmp_path)


def test_an_error_while_writing_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "poses.jsonl"
    path.write_text("complete old content\n")
    with pytest.raises(RuntimeError, match="interrupted"), atomicio.atomic_open(path) as f:
        f.write("half of the new")
        f.flush()
        raise RuntimeError("interrupted")
    assert path.read_text() == "complete old content\n"
    assert no_temp_files(tmp_path)


def test_a_full_disk_keeps_the_old_file_and_names_it(tmp_path: Path) -> None:
    path = tmp_path / "big.bin"
    path.write_bytes(b"old")
    code = f"from navapp import atomicio; atomicio.write_bytes({str(path)!r}, bytes(1000))"
    done = run_limited(["-c", code], Path.cwd())
    assert done.returncode == 1
    assert done.stderr.splitlines()[-1] == (
        f"navapp.atomicio.WriteError: {path}: cannot write (File too large)"
    )
    assert path.read_bytes() == b"old" and no_temp_files(tmp_path)


def test_outputs_that_cannot_be_written_are_named(tmp_path: Path) -> None:
    missing = tmp_path / "missing" / "p.jsonl"
    with pytest.raises(atomicio.WriteError) as e:
        atomicio.write_text(missing, "x")
    assert str(e.value) == f"{missing}: cannot write (No such file or directory)"
    with pytest.raises(atomicio.WriteError) as e:
        atomicio.check_writable(missing)
    assert str(e.value) == f"{missing}: cannot write (folder {missing.parent} does not exist)"
    with pytest.raises(atomicio.WriteError, match=r"cannot write \(is a folder\)"):
        atomicio.check_writable(tmp_path)
    with pytest.raises(atomicio.WriteError, match=r"cannot write \(Is a directory\)"):
        atomicio.write_text(tmp_path, "x")
    assert atomicio.check_writable(tmp_path / "ok.json") == tmp_path / "ok.json"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_is_refused_before_any_work(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(atomicio.WriteError, match="is not writable"):
            atomicio.check_writable(ro / "x.json")
    finally:
        ro.chmod(0o700)


def test_rig_written_over_its_own_input_survives_a_failed_write(tmp_path: Path) -> None:
    """``calibrate apply --rig rig.json`` (the default --out is the rig itself), as
    ``coil-centre --rig rig.json --out rig.json``: the input stays whole until the new
    content is, and a failed write names the file in one line."""
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(RIG_DICT, indent=1))
    before = rig.read_bytes()
    calib = tmp_path / "cam0.json"
    K = [[700.0, 0, 321.0], [0, 700.0, 239.0], [0, 0, 1]]
    calib.write_text(json.dumps({"K": K, "dist": [0, 0, 0, 0, 0], "width": 640, "height": 480}))
    args = ["-m", "navapp.cli", "calibrate", "apply", str(calib), "--rig", str(rig)]
    done = run_limited([*args, "--camera", "cam0"], Path.cwd())
    assert done.returncode == 2, done.stderr
    assert done.stderr == f"error: {rig}: cannot write (File too large)\n"
    assert rig.read_bytes() == before and no_temp_files(tmp_path)
    done = subprocess.run(
        [sys.executable, *args, "--camera", "cam0"], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(rig.read_text())["cameras"][0]["K"] == K
    assert no_temp_files(tmp_path)
