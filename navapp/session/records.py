"""One journal line of a session folder, and the sidecar that counts them (docs/design.md).

Each line of ``<session>/session.jsonl`` is a JSON object

    {"seq": 7, "t": 1712345678.123, "kind": "pulse", "data": {...}, "crc32": "89abcdef"}

``seq`` counts from 0 (the ``session`` header), ``t`` is the wall clock (Unix seconds), and
``crc32`` is the CRC-32 of the line's own bytes up to ``,"crc32"`` with ``}`` appended (the
object without its checksum, exactly as written), so a torn or altered line is detected
without re-serialising. ``session.jsonl.last`` is one fixed-width ASCII line
``navapp-session-last/1 seq=<20 digits> crc32=<8 hex>`` (the CRC-32 of the text before
`` crc32=``): the ``seq`` of the last record written, overwritten in place.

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
``mep`` {pulse_seq, mep} is the MEP of the pulse journalled as record ``pulse_seq``
(``MepResult.to_json``), appended once the EMG after the pulse has arrived: the pulse is on
disk at once, and the journal stays append-only.
``device_calibration`` {name, width, height, file, sha256, rms_px}: a browser device's camera
calibrated from its page (``calibrations/<file>``), used again for a device of that name at
that resolution; a later one for the same name and size replaces it.
``active`` is the active target after the change, so replay never re-derives app policy.
"""

from __future__ import annotations

import json
import zlib
from datetime import UTC, datetime

from navapp.errors import UserError

FORMAT = "navapp-session/1"
JOURNAL = "session.jsonl"
TORN = "session.jsonl.torn"
LAST = "session.jsonl.last"  # the sequence number of the last record written (see Session)
_LAST_HEAD = "navapp-session-last/1 seq="
_LAST_SIZE = len(_LAST_HEAD) + 20 + len(" crc32=") + 8 + 1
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
    "mep",
    "device_calibration",
)


class SessionError(UserError):
    """A session folder or file that cannot be used; the message names the file."""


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


def iso_time(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).astimezone().isoformat(timespec="milliseconds")


def records_text(n: int) -> str:
    return f"{n} record{'' if n == 1 else 's'}"
