"""Session folder: a crash-safe journal of the clinical state, and its exports.

``records.py`` is the journal's line format, ``state.py`` what the lines replay into,
``journal.py`` the writer (``Session``) and reader (``open_session``) of a folder,
``exports.py`` the CSV and JSON exports, ``targets_import.py`` the targets CSV importer.
The folder and the record kinds are in docs/design.md (*The session folder*). No asyncio,
no web: the app calls it on its loop, ``navapp export-session`` offline.
"""

from navapp.session.exports import (
    PULSE_COLUMNS,
    TARGET_COLUMNS,
    csv_text_cell,
    csv_text_value,
    pulses_csv,
    pulses_json,
    targets_csv,
    targets_json,
    write_exports,
)
from navapp.session.journal import Session, open_session
from navapp.session.records import (
    FORMAT,
    JOURNAL,
    KINDS,
    LAST,
    TORN,
    SessionError,
    decode_last,
    decode_record,
    encode_last,
    encode_record,
)
from navapp.session.state import AcceptedRegistration, PendingTarget, SessionState
from navapp.session.targets_import import TargetImportError, read_targets_csv

__all__ = [
    "FORMAT",
    "JOURNAL",
    "KINDS",
    "LAST",
    "PULSE_COLUMNS",
    "TARGET_COLUMNS",
    "TORN",
    "AcceptedRegistration",
    "PendingTarget",
    "Session",
    "SessionError",
    "SessionState",
    "TargetImportError",
    "csv_text_cell",
    "csv_text_value",
    "decode_last",
    "decode_record",
    "encode_last",
    "encode_record",
    "open_session",
    "pulses_csv",
    "pulses_json",
    "read_targets_csv",
    "targets_csv",
    "targets_json",
    "write_exports",
]
