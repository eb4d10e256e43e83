"""What a session journal replays into: targets, the accepted registration, pulses.

``replay`` applies the records of ``records.py`` in order; a line that cannot be decoded or
applied is reported (file and line number) and skipped, and the rest is recovered. Each
record carries what it changes (the active target after the change, what an undo
restores), so replay never re-derives the app's policy.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from navapp.motor import MepResult
from navapp.session.records import JOURNAL, decode_record, records_text
from navapp.targeting import OnTargetThresholds, StimulationEvent, Target

UNDO_DEPTH = 20  # undoable changes kept (renames, deletes, thresholds edits)


@dataclass(frozen=True)
class AcceptedRegistration:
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
    def from_json(cls, d: dict) -> AcceptedRegistration:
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
    registration: AcceptedRegistration | None = None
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
    # "<name> <width>x<height>" -> the latest device_calibration record's data
    device_calibrations: dict[str, dict] = field(default_factory=dict)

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
            self.registration = AcceptedRegistration.from_json(d)
            self.fiducials_head.update(self.registration.fiducials_head)
        elif kind == "pulse":
            ev = StimulationEvent.from_json(d["event"])
            self.pulses.append(PulseRecord(int(rec["seq"]), float(rec["t"]), ev))
        elif kind == "mep":
            i = self.pulse_index(int(d["pulse_seq"]))
            p = self.pulses[i]
            ev = p.event.with_mep(MepResult.from_json(d["mep"]))
            self.pulses[i] = PulseRecord(p.seq, p.wall_s, ev)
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
        elif kind == "device_calibration":
            w, h = int(d["width"]), int(d["height"])
            if not isinstance(d.get("file"), str) or not isinstance(d.get("sha256"), str):
                raise ValueError("device_calibration: no file or sha256")
            self.device_calibrations[f"{d['name']} {w}x{h}"] = d

    def pulse_index(self, seq: int) -> int:
        """The index in ``pulses`` of the pulse journalled as record ``seq``."""
        for i in range(len(self.pulses) - 1, -1, -1):  # an MEP follows its pulse closely
            if self.pulses[i].seq == seq:
                return i
        raise ValueError(f"no pulse was journalled as record {seq}")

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
                f"({records_text(gap)} missing before it)"
            )
        st.last_seq, skipped = seq, False
    return st
