"""Records lost from a session journal are told, never silently taken for a fresh session.

``session.jsonl.last`` keeps the sequence number of the last record written (fsync'd after
the record), so a journal cut short at a line boundary or emptied says how many records are
missing; the demo never seeds its targets into such a folder.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from navapp.session import JOURNAL, LAST, Session, decode_last, encode_last, open_session
from tests.test_session import Demo, fill


def journal_lines(folder: Path) -> list[str]:
    return (folder / JOURNAL).read_text().splitlines(keepends=True)


def cut_to_half(folder: Path) -> int:
    """Truncate the journal at the line boundary nearest half its size; lines removed."""
    lines = journal_lines(folder)
    size, keep = sum(map(len, lines)), []
    for ln in lines:
        if sum(map(len, keep)) + len(ln) > size // 2:
            break
        keep.append(ln)
    (folder / JOURNAL).write_text("".join(keep))
    return len(lines) - len(keep)


def test_sequence_record_is_fixed_width_and_checked() -> None:
    assert len(encode_last(0)) == len(encode_last(10**12))
    assert decode_last(encode_last(41)) == 41
    data = bytearray(encode_last(41))
    data[30] ^= 1
    with pytest.raises(ValueError, match="checksum mismatch"):
        decode_last(bytes(data))
    with pytest.raises(ValueError, match="not a navapp sequence record"):
        decode_last(b"41\n")


def test_fresh_folder_keeps_the_last_sequence_number_without_a_word(tmp_path: Path) -> None:
    s = Session(tmp_path)
    fill(s)
    s.close()
    assert decode_last((tmp_path / LAST).read_bytes()) == s.state.last_seq == 12
    assert s.state.problems == [] and not s.state.lost
    again = Session(tmp_path)
    again.close()
    assert again.state.problems == [] and not again.state.lost


def test_journal_cut_to_half_says_how_many_records_are_missing(tmp_path: Path) -> None:
    s = Session(tmp_path)
    fill(s)
    s.close()
    removed = cut_to_half(tmp_path)
    assert 0 < removed < 13
    journal = tmp_path / JOURNAL
    for st in (open_session(tmp_path), Session(tmp_path).state):  # reader, then writer
        (line,) = st.problems
        assert line.startswith(f"{journal}: {removed} records missing at the end: the journal ")
        assert f"ends at sequence {12 - removed}, {LAST} says 12 was written" in line
        assert st.missing_records == removed and st.lost
    # Writing goes on after the lost numbers, so the gap stays in the journal for good.
    s = Session(tmp_path)
    s.points_cleared()
    s.close()
    assert s.state.last_seq == 13
    st = Session(tmp_path).state
    (line,) = st.problems
    assert f"sequence jumps from {12 - removed} to 13 ({removed} records missing" in line
    assert st.missing_records == removed and st.lost


def test_emptied_journal_says_so_and_is_not_fresh(tmp_path: Path) -> None:
    s = Session(tmp_path)
    fill(s)
    s.close()
    (tmp_path / JOURNAL).write_bytes(b"")
    st = open_session(tmp_path)
    assert st.problems == [
        f"{tmp_path / JOURNAL}: 13 records missing at the end: the journal is empty, {LAST} "
        "says 12 was written (the file was cut short or replaced)"
    ]
    s = Session(tmp_path)
    s.close()
    assert s.state.lost and s.state.missing_records == 13 and not s.state.restored
    assert s.state.last_seq == 13  # the new header follows the lost records
    (tmp_path / JOURNAL).unlink()  # the journal gone altogether: the reader still says it
    (line,) = open_session(tmp_path).problems
    assert "14 records missing at the end: the journal is missing" in line


def test_missing_or_damaged_sidecar_is_said_and_mended(tmp_path: Path) -> None:
    s = Session(tmp_path)
    fill(s)
    s.close()
    last = tmp_path / LAST
    last.unlink()
    (line,) = Session(tmp_path).state.problems
    assert line == (
        f"{last}: missing; cannot tell whether records are missing at the end of {JOURNAL}"
    )
    assert decode_last(last.read_bytes()) == 12 and Session(tmp_path).state.problems == []
    last.write_bytes(b"garbage")
    (line,) = open_session(tmp_path).problems
    assert line.startswith(f"{last}: damaged (not a navapp sequence record (7 bytes));")
    Session(tmp_path).close()
    assert decode_last(last.read_bytes()) == 12
    last.unlink()
    last.mkdir()  # a sidecar that cannot be read nor written: said, and the journal works
    s = Session(tmp_path)
    s.points_cleared()
    s.close()
    assert any(f"{last}: cannot read (Is a directory)" in p for p in s.state.problems)
    assert any(f"{last}: cannot write (Is a directory)" in p for p in s.state.problems)
    assert open_session(tmp_path).last_seq == 13


def test_emptied_journal_without_sidecar_is_an_unknown_loss(tmp_path: Path) -> None:
    s = Session(tmp_path)
    s.use_rig({"cameras": [{"name": "cam0"}]})
    s.close()
    (tmp_path / JOURNAL).write_bytes(b"")
    (tmp_path / LAST).unlink()
    st = Session(tmp_path).state
    assert st.missing_records is None and st.lost
    assert st.problems == [
        f"{tmp_path / JOURNAL}: empty but the folder holds rig.json: its records are lost "
        "(how many is unknown)"
    ]


def test_journal_one_record_ahead_of_the_sidecar_is_the_crash_window(tmp_path: Path) -> None:
    s = Session(tmp_path)
    fill(s)
    s.close()
    (tmp_path / LAST).write_bytes(encode_last(11))  # killed between the record and the sidecar
    assert open_session(tmp_path).problems == []
    assert Session(tmp_path).state.problems == []


# ---- acceptance: the real demo process and the export command ----------------------------
def said(demo: Demo, start: str) -> list[str]:
    """The demo's stderr lines starting so (waiting for its reader thread to catch up)."""
    demo.said(start)
    return [ln for ln in demo.stderr if ln.startswith(start)]


def export_session(folder: Path, out: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "navapp.cli", "export-session", str(folder), "--out", str(out)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_demo_and_export_say_how_many_records_are_missing(tmp_path: Path) -> None:
    folder = tmp_path / "session"
    demo = Demo(folder)
    try:
        assert demo.call("/api/pulse", {"label": "p0"}, "POST")[0] == 201
        assert demo.call("/api/pulse", {"label": "p1"}, "POST")[0] == 201
        assert demo.call("/api/status")[1]["errors"] == []  # a fresh folder: not a word
        demo.kill()
        assert not [ln for ln in demo.stderr if "navapp: session: " in ln]
        written = len(journal_lines(folder))
        removed = cut_to_half(folder)
        want = f"{folder / JOURNAL}: {removed} records missing at the end"
        done = export_session(folder, tmp_path / "export")
        assert done.returncode == 0 and f"warning: {want}" in done.stderr

        demo = Demo(folder)
        assert said(demo, f"navapp: session: {want}")
        assert any(e.startswith(want) for e in demo.call("/api/status")[1]["errors"])
        demo.kill()

        (folder / JOURNAL).write_bytes(b"")
        demo = Demo(folder)
        lost = f"{folder / JOURNAL}: "
        lines = said(demo, f"navapp: session: {lost}")
        assert any("records missing at the end: the journal is empty" in ln for ln in lines)
        status = demo.call("/api/status")[1]
        assert any("the journal is empty" in e for e in status["errors"])
        assert status["targets"]["targets"] == [] and demo.call("/api/pulses")[1] == []
        demo.kill()
        kinds = [ln.split('"kind":"')[1].split('"')[0] for ln in journal_lines(folder)]
        assert "target_added" not in kinds and "registration" not in kinds  # nothing seeded
        assert written > len(kinds)
    finally:
        if demo.proc.poll() is None:
            demo.kill()
