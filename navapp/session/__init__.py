"""Session folder: a crash-safe journal of the clinical state, and its exports.

``records.py`` is the journal's line format, ``state.py`` what the lines replay into,
``journal.py`` the writer (``Session``) and reader (``open_session``) of a folder,
``exports.py`` navapp's CSV and JSON exports, ``brainsight.py``, ``localite.py`` and
``bids.py`` the other tools' formats (``spaces.py``: their coordinate spaces and coil axes;
``pulse_fields.py``: what each reads off a pulse), ``export_formats.py`` all of them by
format; ``targets_import.py`` the targets CSV importer, ``target_files.py`` the import of
any of them (navapp CSV, MNI CSV, Brainsight, Localite) told from the content.
The folder and the record kinds are in docs/design.md (*The session folder*). No asyncio,
no web: the app calls it on its loop, ``navapp export-session`` offline.
"""

from navapp.session.export_formats import (
    FORMATS,
    WEB_FILES,
    export_files,
    write_session_exports,
)
from navapp.session.exports import (
    PULSE_COLUMNS,
    TARGET_COLUMNS,
    csv_text_cell,
    csv_text_value,
    pulses_csv,
    pulses_json,
    targets_csv,
    targets_json,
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
from navapp.session.spaces import TEMPLATE_SPACE, mri_space_label
from navapp.session.state import AcceptedRegistration, PendingTarget, SessionState
from navapp.session.target_files import detect_format, read_target_file
from navapp.session.targets_import import PoseTarget, TargetImportError, read_targets_csv

__all__ = [
    "FORMAT",
    "FORMATS",
    "JOURNAL",
    "KINDS",
    "LAST",
    "PULSE_COLUMNS",
    "TARGET_COLUMNS",
    "TEMPLATE_SPACE",
    "TORN",
    "WEB_FILES",
    "AcceptedRegistration",
    "PendingTarget",
    "PoseTarget",
    "Session",
    "SessionError",
    "SessionState",
    "TargetImportError",
    "csv_text_cell",
    "csv_text_value",
    "decode_last",
    "decode_record",
    "detect_format",
    "encode_last",
    "encode_record",
    "export_files",
    "mri_space_label",
    "open_session",
    "pulses_csv",
    "pulses_json",
    "read_target_file",
    "read_targets_csv",
    "targets_csv",
    "targets_json",
    "write_session_exports",
]
