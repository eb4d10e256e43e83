"""The journal of a session folder: a crash-safe log of the clinical state.

Targets, the accepted registration and the pulse log are clinical data: they must survive
a crash, a reload and the next day (InVesalius users lose markers on restore). Every change
is one line appended to ``<session>/session.jsonl`` (``records.py``) and fsync'd before the
app answers, so a SIGKILL loses at most the change being written. On start the journal is
replayed into a ``SessionState`` (``state.py``). A torn last line (no newline: the write the
kill interrupted) is moved to ``session.jsonl.torn`` and cut off.

Lost records are told, not silently taken for a shorter session: after each record is on
disk, ``session.jsonl.last`` is overwritten in place (fsync'd) with that record's ``seq``. A
journal that ends before that number (cut short, emptied, replaced) says on start how many
records are missing, and writing continues after the lost numbers so the gap stays
visible. The journal may be one record ahead of it (a kill between the two writes); a
missing or damaged sidecar is said and written again.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from navapp import atomicio
from navapp.motor import MepResult
from navapp.session.export_formats import write_session_exports
from navapp.session.records import (
    FORMAT,
    JOURNAL,
    LAST,
    TORN,
    SessionError,
    decode_last,
    encode_last,
    encode_record,
    iso_time,
    records_text,
)
from navapp.session.state import (
    AcceptedRegistration,
    PendingTarget,
    PulseRecord,
    SessionState,
    Undoable,
    replay,
)
from navapp.targeting import OnTargetThresholds, StimulationEvent, Target

# Files a session folder holds besides the journal: with these and no journal, records were lost.
_SESSION_FILES = ("rig.json", "calibrations", TORN, "targets.csv", "pulses.csv")
RIG = "rig.json"
CALIBRATIONS = "calibrations"


def _read_last(folder: Path) -> tuple[int | None, str | None]:
    """The sequence number ``session.jsonl.last`` holds (None if it has none) and a line
    saying why it is unusable, if it is there but cannot be read."""
    path = folder / LAST
    try:
        return decode_last(path.read_bytes()), None
    except FileNotFoundError:
        return None, None
    except OSError as e:
        return None, f"{path}: cannot read ({e.strerror})"
    except ValueError as e:
        return None, f"{path}: damaged ({e})"


def account_for_lost_records(st: SessionState, folder: Path) -> int | None:
    """Compare the journal with ``session.jsonl.last`` and say (in ``st.problems``) how many
    records are missing at its end; sets ``st.missing_records`` and returns the last
    sequence number written (None when unknown), after which a writer continues."""
    journal = folder / JOURNAL
    last, unusable = _read_last(folder)
    if unusable is not None:
        st.problems.append(f"{unusable}; cannot tell whether records are missing at the end")
    if last is not None and last > st.last_seq:
        missing = last - st.last_seq
        st.missing_records = (st.missing_records or 0) + missing
        ends = "is empty" if st.last_seq < 0 else f"ends at sequence {st.last_seq}"
        if not journal.exists():
            ends = "is missing"
        st.problems.append(
            f"{journal}: {records_text(missing)} missing at the end: the journal {ends}, {LAST} "
            f"says {last} was written (the file was cut short or replaced)"
        )
    elif last is not None and last < st.last_seq - 1:
        st.problems.append(
            f"{folder / LAST}: says sequence {last} but {JOURNAL} reaches {st.last_seq} "
            "(an older copy); rewritten"
        )
    elif last is None and st.last_seq >= 0 and unusable is None:
        st.problems.append(
            f"{folder / LAST}: missing; cannot tell whether records are missing at the end of "
            f"{JOURNAL}"
        )
    if last is None and st.last_seq < 0:
        held = [n for n in _SESSION_FILES if (folder / n).exists()]
        if held:
            st.missing_records = None
            st.problems.append(
                f"{journal}: {'empty' if journal.exists() else 'missing'} but the folder holds "
                f"{', '.join(held)}: its records are lost (how many is unknown)"
            )
    return last


class Session:
    """The journal of one session folder (or, without a folder, the same state in memory).

    Writers call the ``target_*``/``registration``/``pulse`` methods, which append, flush
    and fsync the record before updating ``state``: when they return, the change is on disk.
    """

    def __init__(self, folder: str | Path | None, clock: Callable[[], float] = time.time):
        self.folder = None if folder is None else Path(folder)
        self._clock = clock
        self._lock = threading.Lock()
        self._file: io.TextIOWrapper | None = None
        self._last_fd: int | None = None
        if self.folder is None:
            self.state = SessionState()
            self._append("session", {"format": FORMAT, "created": iso_time(self._clock())})
            return
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SessionError(
                f"{self.folder}: cannot be the session folder ({e.strerror})"
            ) from None
        path = self.folder / JOURNAL
        torn = self._cut_torn_tail(path)
        try:
            with open(path, encoding="utf-8", errors="replace", newline="\n") as f:
                self.state = replay(f, str(path))
        except FileNotFoundError:
            self.state = SessionState()
        except OSError as e:
            raise SessionError(f"{path}: cannot read ({e.strerror})") from None
        if torn:
            self.state.problems.append(torn)
        last = account_for_lost_records(self.state, self.folder)
        if last is not None and last > self.state.last_seq:
            self.state.last_seq = last  # numbering goes on after the lost records: the gap stays
        new = not path.exists()
        try:
            self._file = open(path, "a", encoding="utf-8", newline="\n")  # noqa: SIM115
        except OSError as e:
            raise SessionError(f"{path}: cannot open for writing ({e.strerror})") from None
        rewrite = last != self.state.last_seq
        self._open_last(rewrite)
        if new or rewrite:
            atomicio.fsync_dir(self.folder)
        if self.state.created_s is None:
            self._append("session", {"format": FORMAT, "created": iso_time(self._clock())})

    @property
    def path(self) -> Path | None:
        return None if self.folder is None else self.folder / JOURNAL

    def _open_last(self, rewrite: bool) -> None:
        """Open ``session.jsonl.last`` to keep it at the last sequence number written, so a
        journal cut short or emptied later is told apart from a fresh one; ``rewrite`` brings
        a missing, damaged or stale one up to date now. A sidecar that cannot be written is
        said once (the journal still works)."""
        path = self.folder / LAST
        try:
            self._last_fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
            if rewrite and self.state.last_seq >= 0:
                self._write_last()
        except OSError as e:
            self._drop_last(f"{path}: cannot write ({e.strerror}); lost records will not be told")

    def _write_last(self) -> None:
        os.lseek(self._last_fd, 0, os.SEEK_SET)  # overwritten in place: one short write
        os.write(self._last_fd, encode_last(self.state.last_seq))
        os.fsync(self._last_fd)

    def _drop_last(self, problem: str) -> None:
        self.state.problems.append(problem)
        if self._last_fd is not None:
            os.close(self._last_fd)
            self._last_fd = None

    @staticmethod
    def _cut_torn_tail(path: Path) -> str | None:
        """Move an unterminated last line (a write cut short) aside, so appends start clean."""
        try:
            with open(path, "rb+") as f:
                data = f.read()
                if not data or data.endswith(b"\n"):
                    return None
                keep = data.rfind(b"\n") + 1
                with open(path.with_name(TORN), "ab") as t:
                    t.write(data[keep:] + b"\n")
                    t.flush()
                    os.fsync(t.fileno())
                f.truncate(keep)
                f.flush()
                os.fsync(f.fileno())
        except FileNotFoundError:
            return None
        except OSError as e:
            raise SessionError(f"{path}: cannot repair ({e.strerror})") from None
        line = data.count(b"\n", 0, keep) + 1
        return (
            f"{path}: line {line}: torn last record ({len(data) - keep} bytes, a write cut "
            f"short); moved to {TORN}"
        )

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
            if self._last_fd is not None:
                os.close(self._last_fd)
                self._last_fd = None

    def _append(self, kind: str, data: dict) -> dict:
        with self._lock:
            rec = {"seq": self.state.last_seq + 1, "t": self._clock(), "kind": kind, "data": data}
            line = encode_record(rec["seq"], kind, data, rec["t"])
            if self._file is not None:
                try:
                    self._file.write(line)
                    self._file.flush()
                    os.fsync(self._file.fileno())
                except OSError as e:
                    raise SessionError(f"{self.path}: cannot write ({e.strerror})") from None
            self.state.apply(rec)
            self.state.last_seq = rec["seq"]
            if self._last_fd is not None:  # after the record is on disk: never ahead of it
                try:
                    self._write_last()
                except OSError as e:
                    path = self.folder / LAST
                    self._drop_last(f"{path}: cannot write ({e.strerror}); lost records not told")
            return rec

    # ---- the changes ----------------------------------------------------------------------
    def target_added(self, tid: str, target: Target, active: str | None) -> None:
        self._append("target_added", {"id": tid, "target": target.to_json(), "active": active})

    def target_renamed(self, tid: str, name: str) -> None:
        self._append("target_renamed", {"id": tid, "name": name})

    def target_deleted(self, tid: str, active: str | None) -> None:
        self._append("target_deleted", {"id": tid, "active": active})

    def target_activated(self, tid: str | None) -> None:
        self._append("target_activated", {"id": tid})

    def target_confirmed(self, tid: str, target: Target, active: str | None) -> None:
        """The pending target, confirmed (maybe renamed), becomes target ``tid``."""
        data = {"id": tid, "target": target.to_json(), "active": active, "pending": True}
        self._append("target_added", data)

    def target_thresholds(self, tid: str, thresholds: OnTargetThresholds | None) -> None:
        th = None if thresholds is None else thresholds.to_json()
        self._append("target_thresholds", {"id": tid, "thresholds": th})

    def target_pending(self, pending: PendingTarget) -> None:
        self._append("target_pending", pending.to_json())

    def pending_cancelled(self) -> None:
        self._append("target_pending_cancelled", {})

    def undo(self, active: str | None) -> Undoable:
        """Undo the last undoable change; ``active``: the active target after it (a
        restored target may become active again). Returns what was undone."""
        if not self.state.undo_stack:
            raise SessionError("nothing to undo")
        u = self.state.undo_stack[-1]
        extra = {"active": active} if u.kind == "target_deleted" else {}
        self._append("undo", {"undoes": u.seq, "kind": u.kind, "id": u.tid} | u.restore | extra)
        return u

    def registration_set(self, reg: AcceptedRegistration) -> None:
        self._append("registration", reg.to_json())

    def pulse(self, event: StimulationEvent) -> PulseRecord:
        """Log a pulse; on return it is on disk (fsync'd)."""
        self._append("pulse", {"event": event.to_json()})
        return self.state.pulses[-1]

    def mep(self, pulse_seq: int, mep: MepResult) -> PulseRecord:
        """Add the MEP to the pulse journalled as record ``pulse_seq`` (its own record: the
        pulse line is never rewritten); returns the pulse with it."""
        i = self.state.pulse_index(pulse_seq)  # refused before anything is written
        self._append("mep", {"pulse_seq": int(pulse_seq), "mep": mep.to_json()})
        return self.state.pulses[i]

    def fiducial(self, name: str, point_head: np.ndarray) -> None:
        point = np.asarray(point_head, float).tolist()
        self._append("fiducial", {"name": name, "point_head": point})

    def scalp_point(self, point_head: np.ndarray) -> None:
        self._append("scalp_point", {"point_head": np.asarray(point_head, float).tolist()})

    def points_cleared(self) -> None:
        self._append("points_cleared", {})

    def device_calibration(
        self, name: str, size: tuple[int, int], file: Path, sha256: str, rms_px: float | None
    ) -> None:
        """Journal a browser device's calibration, written beforehand to ``file`` (in the
        folder's ``calibrations/``), with its checksum ``sha256``: a restart takes it up
        again if the file still has it."""
        data = {
            "name": name,
            "width": int(size[0]),
            "height": int(size[1]),
            "file": file.name,
            "sha256": sha256,
            "rms_px": rms_px,
        }
        self._append("device_calibration", data)

    def use_rig(
        self, rig: dict, files: Iterable[str | Path] = (), source: str = "config"
    ) -> str | None:
        """Keep the rig in use (``rig.json``) and its calibration files (``calibrations/``)
        in the folder, written atomically, and journal which rig it is and where it came
        from (``config``: given at start; ``calibration``: made in the app). Returns a one-line
        warning when it differs from the rig the session last used (the old ``rig.json`` is
        kept as ``rig.<sha12>.json``); ``None`` otherwise."""
        text = json.dumps(rig, indent=1, sort_keys=True)
        sha = hashlib.sha256(text.encode()).hexdigest()
        blobs: dict[str, bytes] = {}
        for f in files:
            try:
                blobs[Path(f).name] = Path(f).read_bytes()
            except OSError as e:
                raise SessionError(f"{f}: cannot read calibration ({e.strerror})") from None
        shas = {k: hashlib.sha256(v).hexdigest() for k, v in blobs.items()}
        cams = [str(c.get("name")) for c in rig.get("cameras", []) if isinstance(c, dict)]
        old = self.state.rig
        old_files = dict((old or {}).get("files") or {})
        if old is not None and old.get("sha256") == sha and old_files | shas == old_files:
            return None  # the same rig (started again with the files it was made from)
        if source == "calibration":  # an intended change: the folder keeps every file
            shas = old_files | shas
        warning = None
        if old is not None and source != "calibration":
            diff = [] if old.get("sha256") == sha else [f"rig {old['sha256'][:12]} -> {sha[:12]}"]
            changed = sorted(k for k in {*shas, *(old.get("files") or {})}
                             if shas.get(k) != (old.get("files") or {}).get(k))  # fmt: skip
            if changed:
                diff.append(f"calibrations {', '.join(changed)}")
            warning = f"the rig differs from this session's ({'; '.join(diff)}); continuing"
        if self.folder is not None:
            try:
                if old is not None and old.get("sha256") != sha and (self.folder / RIG).exists():
                    os.replace(self.folder / RIG, self.folder / f"rig.{old['sha256'][:12]}.json")
                atomicio.write_text(self.folder / RIG, text)
                if blobs:
                    (self.folder / CALIBRATIONS).mkdir(exist_ok=True)
                for name, data in blobs.items():
                    atomicio.write_bytes(self.folder / CALIBRATIONS / name, data)
            except OSError as e:
                raise SessionError(f"{e.filename}: cannot write ({e.strerror})") from None
        self._append("rig", {"sha256": sha, "cameras": cams, "files": shas, "source": source})
        return warning

    # ---- exports ------------------------------------------------------------------------
    def write_exports(self, out: str | Path | None = None) -> list[Path]:
        """targets.csv/json and pulses.csv/json into ``out`` (default: the session folder)."""
        folder = Path(out) if out is not None else self.folder
        if folder is None:
            raise SessionError("no folder to export into")
        return write_session_exports(self.state, folder, ("navapp",))


def open_session(folder: str | Path) -> SessionState:
    """Read a session folder's state without writing to it (offline export, inspection)."""
    path = Path(folder) / JOURNAL
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        if not (Path(folder) / LAST).exists():  # not a session folder at all
            raise SessionError(f"{path}: cannot read (No such file or directory)") from None
        text = ""  # a session folder whose journal is gone: say how many records it had
    except OSError as e:
        raise SessionError(f"{path}: cannot read ({e.strerror})") from None
    lines = text.split("\n")
    st = replay((ln + "\n" for ln in lines[:-1]), str(path))
    if lines[-1]:
        st.problems.append(
            f"{path}: line {len(lines)}: torn last record ({len(lines[-1])} bytes); ignored"
        )
    account_for_lost_records(st, Path(folder))
    return st
