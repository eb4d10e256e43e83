"""Session folder: a crash-safe journal of the clinical state, and its exports.

Targets, the accepted registration and the pulse log are clinical data: they must survive
a crash, a reload and the next day (InVesalius users lose markers on restore). Every change
is one line appended to ``<session>/session.jsonl`` and fsync'd before the app answers, so
a SIGKILL loses at most the change being written. On start the journal is replayed into
a ``SessionState``. Each line is a JSON object

    {"seq": 7, "t": 1712345678.123, "kind": "pulse", "data": {...}, "crc32": "89abcdef"}

``seq`` counts from 0 (the ``session`` header), ``t`` is the wall clock (Unix seconds), and
``crc32`` is the CRC-32 of the line's own bytes up to ``,"crc32"`` with ``}`` appended (the
object without its checksum, exactly as written), so a torn or altered line is detected
without re-serialising. A torn last line (no newline: the write the kill interrupted) is
moved to ``session.jsonl.torn`` and cut off; any other bad line is reported (file and line
number) and skipped, and the rest is recovered.

Lost records are told, not silently taken for a shorter session: after each record is on
disk, ``session.jsonl.last`` is overwritten in place (fsync'd) with that record's ``seq``,
one fixed-width ASCII line ``navapp-session-last/1 seq=<20 digits> crc32=<8 hex>`` (the
CRC-32 of the text before `` crc32=``). A journal that ends before that number (cut short,
emptied, replaced) says on start how many records are missing, and writing continues after
the lost numbers so the gap stays visible. The journal may be one record ahead of it (a
kill between the two writes); a missing or damaged sidecar is said and written again.

Kinds and their ``data``: ``session`` {format, created}; ``target_added`` {id, target,
active}; ``target_renamed`` {id, name}; ``target_deleted`` {id, active}; ``target_activated``
{id}; ``registration`` {T_head_mri, rms_mm, source, fiducials_head}; ``pulse`` {event};
``rig`` {sha256, cameras, files} (the rig in use, copied to ``rig.json`` with its calibration
files under ``calibrations/``); ``fiducial`` {name, point_head} and ``scalp_point``
{point_head} (the registration workflow's digitized points, kept before acceptance);
``points_cleared`` {} (the operator starts digitizing again; an accepted registration stays);
``target_thresholds`` {id, thresholds} (a target's own on-target limits, the whole set, or
null for the defaults); ``target_pending`` {target, near} (a clicked point awaiting the
operator's confirmation, with its nearest 10-10 label; a new one replaces it) and
``target_pending_cancelled`` {}; a ``target_added`` with ``"pending": true`` is the pending
target confirmed. ``undo`` {undoes, kind, id, ...} reverts the last undoable change (a
rename, a delete, a thresholds edit; at most ``UNDO_DEPTH`` kept), naming the record it
undoes and carrying what it restores (``name``; ``thresholds``; ``target``, ``index`` and
``active`` for a delete), so it replays without re-deriving anything. Older journals have
none of these kinds and replay as before.
``active`` is the active target after the change, so replay never re-derives app policy.

Exports (targets/pulses as CSV and JSON) follow the columns of Brainsight and Localite
exports: time, target, position, orientation, distance to target, angular errors, with the
unit in every column name (``_mm``, ``_deg``). The pure core: no asyncio, no web.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import threading
import time
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from navapp import atomicio
from navapp.errors import UserError
from navapp.geometry import quat_wxyz_from_R, transform_points
from navapp.targeting import (
    OnTargetThresholds,
    StimulationEvent,
    Target,
    ThresholdsError,
    text_problem,
)

FORMAT = "navapp-session/1"
JOURNAL = "session.jsonl"
TORN = "session.jsonl.torn"
LAST = "session.jsonl.last"  # the sequence number of the last record written (see Session)
_LAST_HEAD = "navapp-session-last/1 seq="
_LAST_SIZE = len(_LAST_HEAD) + 20 + len(" crc32=") + 8 + 1
# Files a session folder holds besides the journal: with these and no journal, records were lost.
_SESSION_FILES = ("rig.json", "calibrations", TORN, "targets.csv", "pulses.csv")
_CRC_KEY = ',"crc32":"'
_CRC_TAIL = len(_CRC_KEY) + 8 + 2  # ,"crc32":"xxxxxxxx"}
KINDS = (
    "session",
    "target_added",
    "target_renamed",
    "target_deleted",
    "target_activated",
    "registration",
    "pulse",
    "rig",
    "fiducial",
    "scalp_point",
    "points_cleared",
    "target_thresholds",
    "target_pending",
    "target_pending_cancelled",
    "undo",
)
UNDO_DEPTH = 20  # undoable changes kept (renames, deletes, thresholds edits)
RIG = "rig.json"
CALIBRATIONS = "calibrations"


class SessionError(UserError):
    """A session folder or file that cannot be used; the message names the file."""


class TargetImportError(SessionError):
    """A targets CSV that cannot be imported; the message names the line and column."""


# ---- records ----------------------------------------------------------------------------
def encode_record(seq: int, kind: str, data: dict, t: float) -> str:
    """One journal line (with its newline): the JSON object and its CRC-32."""
    body = json.dumps(
        {"seq": seq, "t": t, "kind": kind, "data": data}, separators=(",", ":"), allow_nan=False
    )
    crc = zlib.crc32(body.encode())
    return f'{body[:-1]}{_CRC_KEY}{crc:08x}"}}\n'


def decode_record(line: str) -> dict:
    """The record of one journal line; ``ValueError`` saying what is wrong with it."""
    line = line.rstrip("\n")
    if len(line) <= _CRC_TAIL or line[-_CRC_TAIL:].find(_CRC_KEY) != 0 or line[-2:] != '"}':
        raise ValueError("no checksum (not a journal record)")
    body = line[:-_CRC_TAIL] + "}"
    want = line[-_CRC_TAIL + len(_CRC_KEY) : -2]
    got = f"{zlib.crc32(body.encode()):08x}"
    if want != got:
        raise ValueError(f"checksum mismatch (stored {want}, computed {got})")
    try:
        rec = json.loads(body)
    except json.JSONDecodeError as e:
        raise ValueError(f"not valid JSON ({e.msg})") from None
    if not isinstance(rec, dict) or not isinstance(rec.get("seq"), int):
        raise ValueError("no sequence number")
    if rec.get("kind") not in KINDS or not isinstance(rec.get("data"), dict):
        raise ValueError(f"unknown record kind {rec.get('kind')!r}")
    return rec


def encode_last(seq: int) -> bytes:
    """The ``session.jsonl.last`` content: fixed width, so it is overwritten in place."""
    head = f"{_LAST_HEAD}{seq:020d}"
    return f"{head} crc32={zlib.crc32(head.encode()):08x}\n".encode()


def decode_last(data: bytes) -> int:
    """The sequence number of a ``session.jsonl.last``; ``ValueError`` saying what is wrong."""
    text = data.decode("ascii", errors="replace")
    if len(data) != _LAST_SIZE or not text.startswith(_LAST_HEAD) or " crc32=" not in text:
        raise ValueError(f"not a navapp sequence record ({len(data)} bytes)")
    head, crc = text.rstrip("\n").rsplit(" crc32=", 1)
    if f"{zlib.crc32(head.encode()):08x}" != crc:
        raise ValueError("checksum mismatch")
    return int(head[len(_LAST_HEAD) :])


# ---- state ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Registration:
    """The accepted ``T_head_mri`` with how it was obtained."""

    T_head_mri: np.ndarray
    rms_mm: float | None
    source: str
    fiducials_head: dict[str, np.ndarray]

    def to_json(self) -> dict:
        return {
            "T_head_mri": np.asarray(self.T_head_mri, float).tolist(),
            "rms_mm": self.rms_mm,
            "source": self.source,
            "fiducials_head": {
                k: np.asarray(v, float).tolist() for k, v in self.fiducials_head.items()
            },
        }

    @classmethod
    def from_json(cls, d: dict) -> Registration:
        T = np.asarray(d["T_head_mri"], float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_head_mri: expected a finite 4x4, got shape {T.shape}")
        rms = d.get("rms_mm")
        fids = {str(k): np.asarray(v, float) for k, v in (d.get("fiducials_head") or {}).items()}
        return cls(T, None if rms is None else float(rms), str(d.get("source", "")), fids)


@dataclass(frozen=True, eq=False)
class PulseRecord:
    """A logged pulse with its journal sequence number and wall-clock time (Unix s)."""

    seq: int
    wall_s: float
    event: StimulationEvent


@dataclass(frozen=True, eq=False)
class PendingTarget:
    """A clicked target the operator has not confirmed yet, and its nearest 10-10 label.
    It is no target: not listed, not streamed, never active."""

    target: Target
    near: str | None

    def to_json(self) -> dict:
        return {"target": self.target.to_json(), "near": self.near}

    @classmethod
    def from_json(cls, d: dict) -> PendingTarget:
        near = d.get("near")
        return cls(Target.from_json(d["target"]), None if near is None else str(near))


@dataclass(frozen=True)
class Undoable:
    """What undoing the change journalled as record ``seq`` restores (see ``undo``)."""

    seq: int
    kind: str
    tid: str
    restore: dict


@dataclass
class SessionState:
    """What a journal replays into; ``problems`` are one-line reports of skipped lines."""

    targets: dict[str, Target] = field(default_factory=dict)
    active_id: str | None = None
    registration: Registration | None = None
    pulses: list[PulseRecord] = field(default_factory=list)
    next_id: int = 1
    rig: dict | None = None
    fiducials_head: dict[str, np.ndarray] = field(default_factory=dict)
    scalp_points_head: list[np.ndarray] = field(default_factory=list)
    created_s: float | None = None
    last_seq: int = -1
    problems: list[str] = field(default_factory=list)
    missing_records: int | None = 0  # records written but not in the journal; None: unknown
    bad_lines: int = 0
    pending: PendingTarget | None = None
    undo_stack: list[Undoable] = field(default_factory=list)

    @property
    def restored(self) -> bool:
        """True when the journal held clinical data (not just a header)."""
        return bool(self.targets or self.pulses or self.registration is not None)

    @property
    def lost(self) -> bool:
        """True when records once written are not in this state (cut off, emptied, damaged):
        such a folder is not a fresh session, whatever is left of it."""
        return self.missing_records != 0 or self.bad_lines > 0

    def apply(self, rec: dict) -> None:
        """Apply one decoded record; ``ValueError`` if it does not fit the state."""
        kind, d = rec["kind"], rec["data"]
        if kind == "session":
            self.created_s = float(rec["t"])
        elif kind == "target_added":
            tid = str(d["id"])
            if tid in self.targets:
                raise ValueError(f"target {tid} added twice")
            target = Target.from_json(d["target"])
            active = d.get("active")
            if active is not None and active != tid and active not in self.targets:
                raise ValueError(f"active target {active!r} does not exist")
            self.targets[tid] = target
            self.active_id = active
            if d.get("pending"):
                self.pending = None
            if tid[1:].isdigit():
                self.next_id = max(self.next_id, int(tid[1:]) + 1)
        elif kind == "target_renamed":
            t = self._target(d["id"])
            self._undoable(rec, "target_renamed", d["id"], {"name": t.name})
            self.targets[d["id"]] = t.renamed(str(d["name"]))
        elif kind == "target_deleted":
            t = self._target(d["id"])
            if d.get("active") == d["id"]:
                raise ValueError(f"deleted target {d['id']!r} cannot stay active")
            before = {"target": t.to_json(), "index": list(self.targets).index(d["id"])}
            self._undoable(rec, "target_deleted", d["id"], before | {"active": self.active_id})
            self._activate(d.get("active"))
            del self.targets[d["id"]]
        elif kind == "target_activated":
            self._activate(d.get("id"))
        elif kind == "registration":
            self.registration = Registration.from_json(d)
            self.fiducials_head.update(self.registration.fiducials_head)
        elif kind == "pulse":
            ev = StimulationEvent.from_json(d["event"])
            self.pulses.append(PulseRecord(int(rec["seq"]), float(rec["t"]), ev))
        elif kind == "rig":
            if not isinstance(d.get("sha256"), str):
                raise ValueError("rig: no sha256")
            self.rig = d
        elif kind == "fiducial":
            self.fiducials_head[str(d["name"])] = _point3(d["point_head"])
        elif kind == "scalp_point":
            self.scalp_points_head.append(_point3(d["point_head"]))
        elif kind == "points_cleared":
            self.fiducials_head.clear()
            self.scalp_points_head.clear()
        elif kind == "target_thresholds":
            t = self._target(d["id"])
            th = None if t.thresholds is None else t.thresholds.to_json()
            self._undoable(rec, "target_thresholds", d["id"], {"thresholds": th})
            self.targets[d["id"]] = t.with_thresholds(_thresholds(d.get("thresholds")))
        elif kind == "target_pending":
            self.pending = PendingTarget.from_json(d)
        elif kind == "target_pending_cancelled":
            self.pending = None
        elif kind == "undo":
            self._undo(d)

    def _undoable(self, rec: dict, kind: str, tid: str, restore: dict) -> None:
        self.undo_stack.append(Undoable(int(rec["seq"]), kind, str(tid), restore))
        del self.undo_stack[:-UNDO_DEPTH]

    def _undo(self, d: dict) -> None:
        """Restore what an ``undo`` record carries; it leaves the undo stack."""
        kind, tid = d["kind"], str(d["id"])
        if kind == "target_renamed":
            self.targets[tid] = self._target(tid).renamed(str(d["name"]))
        elif kind == "target_thresholds":
            self.targets[tid] = self._target(tid).with_thresholds(_thresholds(d["thresholds"]))
        elif kind == "target_deleted":
            if tid in self.targets:
                raise ValueError(f"target {tid} is not deleted")
            items = list(self.targets.items())
            items.insert(int(d["index"]), (tid, Target.from_json(d["target"])))
            active = d.get("active")
            if active is not None and active != tid and active not in self.targets:
                raise ValueError(f"active target {active!r} does not exist")
            self.targets = dict(items)
            self.active_id = active
        else:
            raise ValueError(f"cannot undo a {kind} record")
        self.undo_stack = [u for u in self.undo_stack if u.seq != d["undoes"]]

    def _target(self, tid: Any) -> Target:
        if tid not in self.targets:
            raise ValueError(f"unknown target {tid!r}")
        return self.targets[tid]

    def _activate(self, tid: Any) -> None:
        if tid is not None and tid not in self.targets:
            raise ValueError(f"active target {tid!r} does not exist")
        self.active_id = tid


def _thresholds(v: Any) -> OnTargetThresholds | None:
    return None if v is None else OnTargetThresholds.from_json(v)


def _point3(v: Any) -> np.ndarray:
    p = np.asarray(v, float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"expected a finite 3-vector, got shape {p.shape}")
    return p


def replay(lines: Iterable[str], where: str = JOURNAL) -> SessionState:
    """Rebuild the state from journal lines; bad lines are reported and skipped."""
    st = SessionState()
    skipped = False  # a reported bad line explains the next gap in the sequence
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = decode_record(line)
        except ValueError as e:
            st.problems.append(f"{where}: line {n}: {e}; skipped")
            st.bad_lines, skipped = st.bad_lines + 1, True
            continue
        seq = rec["seq"]
        if seq <= st.last_seq:
            st.problems.append(f"{where}: line {n}: sequence {seq} after {st.last_seq}; skipped")
            st.bad_lines += 1
            continue
        try:
            st.apply(rec)
        except (KeyError, TypeError, ValueError) as e:
            msg = f"{where}: line {n}: {rec['kind']} record does not apply ({e!s:.120}); skipped"
            st.problems.append(msg)
            st.last_seq, skipped, st.bad_lines = seq, False, st.bad_lines + 1
            continue
        if seq != st.last_seq + 1 and not skipped:
            gap = seq - st.last_seq - 1
            st.missing_records = (st.missing_records or 0) + gap
            st.problems.append(
                f"{where}: line {n}: sequence jumps from {st.last_seq} to {seq} "
                f"({_records(gap)} missing before it)"
            )
        st.last_seq, skipped = seq, False
    return st


def _records(n: int) -> str:
    return f"{n} record{'' if n == 1 else 's'}"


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
            f"{journal}: {_records(missing)} missing at the end: the journal {ends}, {LAST} "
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
            self._append("session", {"format": FORMAT, "created": _iso(self._clock())})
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
            self._append("session", {"format": FORMAT, "created": _iso(self._clock())})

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

    def registration_set(self, reg: Registration) -> None:
        self._append("registration", reg.to_json())

    def pulse(self, event: StimulationEvent) -> PulseRecord:
        """Log a pulse; on return it is on disk (fsync'd)."""
        self._append("pulse", {"event": event.to_json()})
        return self.state.pulses[-1]

    def fiducial(self, name: str, point_head: np.ndarray) -> None:
        point = np.asarray(point_head, float).tolist()
        self._append("fiducial", {"name": name, "point_head": point})

    def scalp_point(self, point_head: np.ndarray) -> None:
        self._append("scalp_point", {"point_head": np.asarray(point_head, float).tolist()})

    def points_cleared(self) -> None:
        self._append("points_cleared", {})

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
        return write_exports(self.state, folder)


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


# ---- exports ----------------------------------------------------------------------------
def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).astimezone().isoformat(timespec="milliseconds")


def _xyz(prefix: str, v: np.ndarray | None, scale: float = 1e3, unit: str = "mm") -> dict:
    """x, y, z columns: millimetres to 0.1 um, unit vectors (no unit) to 1e-7."""
    names = [f"{prefix}_{a}_{unit}" if unit else f"{prefix}_{a}" for a in "xyz"]
    if v is None:
        return dict.fromkeys(names)
    digits = 4 if unit else 7
    return {n: round(float(x) * scale, digits) for n, x in zip(names, v, strict=True)}


TARGET_VECTORS = ("point_mri", "entry_mri", "axis_mri", "handle_mri", "normal_mri")
# A target's own on-target limits (empty cells: the defaults), column -> (field, index).
THRESHOLD_COLUMNS = {
    "th_distance_enter_mm": ("distance_mm", 0),
    "th_distance_leave_mm": ("distance_mm", 1),
    "th_tilt_enter_deg": ("tilt_deg", 0),
    "th_tilt_leave_deg": ("tilt_deg", 1),
    "th_twist_enter_deg": ("handle_deg", 0),
    "th_twist_leave_deg": ("handle_deg", 1),
    "th_gap_on_min_mm": ("gap_on_mm", 0),
    "th_gap_on_max_mm": ("gap_on_mm", 1),
    "th_gap_off_min_mm": ("gap_off_mm", 0),
    "th_gap_off_max_mm": ("gap_off_mm", 1),
    "th_dwell_on_s": ("dwell_on_s", None),
    "th_dwell_off_s": ("dwell_off_s", None),
}


def _threshold_cells(th: OnTargetThresholds | None) -> dict:
    if th is None:
        return dict.fromkeys(THRESHOLD_COLUMNS)
    j = th.to_json()
    return {c: j[f] if i is None else j[f][i] for c, (f, i) in THRESHOLD_COLUMNS.items()}


def target_rows(targets: dict[str, Target], active_id: str | None) -> list[dict]:
    """One row per target, MRI frame: points in mm, directions as unit vectors."""
    rows = []
    for tid, t in targets.items():
        row: dict[str, Any] = {"id": tid, "name": t.name, "active": tid == active_id}
        for k in TARGET_VECTORS:
            is_point = k in ("point_mri", "entry_mri")
            row |= _xyz(k, getattr(t, k), 1e3 if is_point else 1.0, "mm" if is_point else "")
        row["source"] = t.source
        row |= _threshold_cells(t.thresholds)
        rows.append(row)
    return rows


def pulse_rows(state: SessionState) -> list[dict]:
    """One row per pulse, Brainsight/Localite-like: time, target, coil position (head
    frame, mm) and orientation (quaternion w,x,y,z), stimulation point, distance to target
    and angular errors (deg)."""
    t0 = state.created_s
    rows = []
    for i, p in enumerate(state.pulses, 1):
        ev = p.event
        T = ev.T_head_coil
        q = None if T is None else quat_wxyz_from_R(np.asarray(T)[:3, :3])
        stim_head = None if ev.stim is None else ev.stim.point_head
        stim_mri = None
        if stim_head is not None and ev.T_head_mri is not None:
            stim_mri = transform_points(np.linalg.inv(ev.T_head_mri), stim_head)
        e = ev.errors
        row: dict[str, Any] = {
            "index": i,
            "time": _iso(p.wall_s),
            "session_time_s": None if t0 is None else round(p.wall_s - t0, 3),
            "label": ev.label,
            "target": "" if ev.target is None else ev.target.name,
        }
        row |= _xyz("coil_head", None if T is None else np.asarray(T)[:3, 3])
        row |= dict(
            zip(
                ("coil_head_qw", "coil_head_qx", "coil_head_qy", "coil_head_qz"), _q(q), strict=True
            )
        )
        row |= _xyz("stim_head", stim_head) | _xyz("stim_mri", stim_mri)
        row |= {
            "distance_to_target_mm": None if e is None else round(e.distance_mm, 3),
            "angle_error_deg": None if e is None else round(e.tilt_deg, 3),
            "twist_error_deg": None if e is None else round(e.handle_deg, 3),
            "depth_error_mm": None if e is None else round(e.gap_mm, 3),
            "coil_offset_mm": None if e is None else round(e.coil_offset_mm, 3),
            "on_target": ev.on_target,
            "axis_hit": None if ev.stim is None else ev.stim.hit,
            "sigma_mm": None if ev.uncertainty is None else round(ev.uncertainty.sigma_mm, 3),
        }
        rows.append(row)
    return rows


def _q(q: np.ndarray | None) -> list[float | None]:
    return [None] * 4 if q is None else [round(float(x), 6) for x in q]


FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_text_cell(text: str) -> str:
    """A text cell a spreadsheet shows as text, never runs as a formula: one that starts
    with ``= + - @`` (after any quotes) gets a leading ``'``, which ``csv_text_value``
    removes again (numbers are written as numbers, so ``-12.5`` stays a number)."""
    return "'" + text if text.lstrip("'").startswith(FORMULA_START) else text


def csv_text_value(cell: str) -> str:
    """The text a ``csv_text_cell`` was made from."""
    return cell[1:] if cell.startswith("'") and cell.lstrip("'").startswith(FORMULA_START) else cell


def _csv_cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, bool):
        return int(v)
    return csv_text_cell(v) if isinstance(v, str) else v


def rows_csv(rows: list[dict], header: list[str]) -> str:
    """CSV text; ``None`` is an empty cell, booleans are 1/0, text cells never formulas."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=header, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _csv_cell(v) for k, v in r.items()})
    return buf.getvalue()


def targets_csv(targets: dict[str, Target], active_id: str | None) -> str:
    return rows_csv(target_rows(targets, active_id), TARGET_COLUMNS)


def targets_json(targets: dict[str, Target], active_id: str | None) -> dict:
    return {
        "format": "navapp-targets/1",
        "frame": "mri",
        "active": active_id,
        "targets": target_rows(targets, active_id),
    }


def pulses_csv(state: SessionState) -> str:
    return rows_csv(pulse_rows(state), PULSE_COLUMNS)


def pulses_json(state: SessionState) -> dict:
    """The table's rows, each with the full recorded event (poses, covariance, target)."""
    rows = pulse_rows(state)
    for r, p in zip(rows, state.pulses, strict=True):
        r["event"] = p.event.to_json()
    return {"format": "navapp-pulses/1", "frame": "head", "pulses": rows}


def write_exports(state: SessionState, folder: Path) -> list[Path]:
    """The four export files, each written atomically (a reader never sees half a file)."""
    out = {
        "targets.csv": targets_csv(state.targets, state.active_id),
        "targets.json": json.dumps(targets_json(state.targets, state.active_id), indent=1),
        "pulses.csv": pulses_csv(state),
        "pulses.json": json.dumps(pulses_json(state), indent=1),
    }
    try:
        folder.mkdir(parents=True, exist_ok=True)
        return [atomicio.write_text(folder / name, text) for name, text in out.items()]
    except OSError as e:
        raise SessionError(f"{e.filename}: cannot write ({e.strerror})") from None


TARGET_COLUMNS = [
    "id",
    "name",
    "active",
    *(f"{k}_{a}_mm" for k in TARGET_VECTORS[:2] for a in "xyz"),
    *(f"{k}_{a}" for k in TARGET_VECTORS[2:] for a in "xyz"),
    "source",
    *THRESHOLD_COLUMNS,
]
PULSE_COLUMNS = [
    "index",
    "time",
    "session_time_s",
    "label",
    "target",
    *(f"coil_head_{a}_mm" for a in "xyz"),
    *(f"coil_head_q{a}" for a in "wxyz"),
    *(f"stim_head_{a}_mm" for a in "xyz"),
    *(f"stim_mri_{a}_mm" for a in "xyz"),
    "distance_to_target_mm",
    "angle_error_deg",
    "twist_error_deg",
    "depth_error_mm",
    "coil_offset_mm",
    "on_target",
    "axis_hit",
    "sigma_mm",
]


# ---- import -----------------------------------------------------------------------------
def _csv_rows(
    reader: csv.DictReader, where: str, lines: list[str], cols: list[str]
) -> Iterable[dict]:
    """The reader's rows; a cell over the csv module's size limit is one line naming it."""
    it = iter(reader)
    while True:
        try:
            row = next(it)
        except StopIteration:
            return
        except csv.Error as e:
            raise TargetImportError(_csv_error(e, reader.line_num, where, lines, cols)) from None
        yield row


def _csv_error(e: csv.Error, n: int, where: str, lines: list[str], cols: list[str]) -> str:
    """One line for a csv.Error; a cell over the size limit is found and named (the
    reader's line count may lag behind the line that holds it)."""
    limit = csv.field_size_limit()
    if "field limit" not in str(e):
        return f"{where}: line {n}: not CSV ({e})"
    for k in range(max(n, 1) - 1, len(lines)):
        cells = lines[k].split(",")
        i = next((i for i, c in enumerate(cells) if len(c) > limit), None)
        if i is not None:
            col = f", column {cols[i]}" if i < len(cols) else ""
            return f"{where}: line {k + 1}{col}: a cell longer than {limit} characters"
    return f"{where}: line {n}: a cell longer than {limit} characters"


def read_targets_csv(
    text: str,
    where: str = "targets.csv",
    complete: Callable[[str, np.ndarray], Target] | None = None,
    check: Callable[[np.ndarray], str | None] | None = None,
    max_rows: int | None = None,
) -> list[Target]:
    """Targets from CSV: ``name`` and ``point_mri_{x,y,z}_mm`` are required (MRI frame, mm);
    ``entry_mri_*_mm``, ``axis_mri_*``, ``handle_mri_*``, ``normal_mri_*`` and ``source``
    are optional (all of the orientation or none). Without them, ``complete(name, point_m)``
    makes the target (entry, axis and handle from the anatomy). ``check(point_m)`` says why
    a point is implausible (or None). Errors name line and column.
    """
    text = text.lstrip("\ufeff")
    lines = text.splitlines()
    reader = csv.DictReader(io.StringIO(text))
    try:
        header = reader.fieldnames
    except csv.Error as e:
        raise TargetImportError(_csv_error(e, reader.line_num, where, lines, [])) from None
    cols = [c.strip() for c in (header or [])]
    if not cols:
        raise TargetImportError(f"{where}: empty file (expected a header line)")
    reader.fieldnames = cols
    need = ["name", "point_mri_x_mm", "point_mri_y_mm", "point_mri_z_mm"]
    missing = [c for c in need if c not in cols]
    if missing:
        raise TargetImportError(
            f"{where}: line 1: missing column(s) {', '.join(missing)} (have: {', '.join(cols)})"
        )
    orient = [c for c in TARGET_COLUMNS if c.startswith(TARGET_VECTORS[1:])]
    has = [c for c in orient if c in cols]
    if has and len(has) != len(orient):
        lack = [c for c in orient if c not in cols]
        raise TargetImportError(
            f"{where}: line 1: orientation columns incomplete: missing {', '.join(lack)}"
        )
    if not has and complete is None:
        raise TargetImportError(
            f"{where}: line 1: no orientation columns and no anatomy to derive them from"
        )
    out = []
    for row in _csv_rows(reader, where, lines, cols):
        n = reader.line_num

        def num(c: str, row: dict = row, n: int = n) -> float:
            raw = (row.get(c) or "").strip()
            try:
                v = float(raw)
            except ValueError:
                raise TargetImportError(
                    f"{where}: line {n}, column {c}: expected a number, got {raw!r:.40}"
                ) from None
            if not math.isfinite(v):
                raise TargetImportError(f"{where}: line {n}, column {c}: not finite ({_cut(raw)})")
            return v

        if not any((v or "").strip() for v in row.values() if isinstance(v, str)):
            continue
        if max_rows is not None and len(out) >= max_rows:
            raise TargetImportError(f"{where}: line {n}: more than {max_rows} targets in one file")
        name = csv_text_value((row.get("name") or "").strip())
        if not name:
            raise TargetImportError(f"{where}: line {n}, column name: empty")
        for problem in (
            text_problem(name, "name"),
            text_problem(row.get("source") or "", "source"),
        ):
            if problem:
                raise TargetImportError(f"{where}: line {n}, column {problem}")
        vec = {
            k: np.array(
                [
                    num(f"{k}_{a}_mm" if k in ("point_mri", "entry_mri") else f"{k}_{a}")
                    for a in "xyz"
                ]
            )
            for k in (TARGET_VECTORS if has else TARGET_VECTORS[:1])
        }
        point = vec["point_mri"] * 1e-3
        problem = check(point) if check is not None else None
        if problem:
            raise TargetImportError(f"{where}: line {n}, columns point_mri_x..z_mm: {problem}")
        given = [c for c in THRESHOLD_COLUMNS if (row.get(c) or "").strip()]
        try:
            th = _row_thresholds({c: num(c) for c in given})
        except ThresholdsError as e:
            raise TargetImportError(f"{where}: line {n}: {e}") from None
        if not has:
            try:
                placed = complete(name, point)  # type: ignore[misc]
            except (ValueError, ArithmeticError) as e:
                raise TargetImportError(f"{where}: line {n}: cannot place {name!r}: {e}") from None
            out.append(placed.with_thresholds(th))
            continue
        dirs = {}
        for k in ("axis_mri", "handle_mri", "normal_mri"):
            norm = float(np.linalg.norm(vec[k]))
            if not 0.9 < norm < 1.1:
                raise TargetImportError(
                    f"{where}: line {n}, columns {k}_x..z: expected a unit vector, "
                    f"length {norm:.3g}"
                )
            dirs[k] = vec[k] / norm
        source = csv_text_value((row.get("source") or "").strip()) or "import"
        out.append(
            Target(
                name,
                point,
                vec["entry_mri"] * 1e-3,
                dirs["axis_mri"],
                dirs["handle_mri"],
                dirs["normal_mri"],
                source,
                th,
            )
        )
    return out


def _cut(text: str, n: int = 40) -> str:
    """A cell for an error message: a 1000-digit number is shown by its length."""
    return text if len(text) <= n else f"a number of {len(text)} characters"


def _row_thresholds(cells: dict[str, float]) -> OnTargetThresholds | None:
    """A row's own limits from its ``th_*`` cells (missing ones: the defaults), or None."""
    if not cells:
        return None
    values = OnTargetThresholds().to_json()
    for c, v in cells.items():
        f, i = THRESHOLD_COLUMNS[c]
        if i is None:
            values[f] = v
        else:
            values[f][i] = v
    return OnTargetThresholds.from_json(values)
