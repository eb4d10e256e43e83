"""Every export of a session by format: navapp's own, Brainsight, Localite and BIDS.

``export_files`` gives the files of one format (name -> text), which ``navapp
export-session --format`` writes and the web app serves; ``WEB_FILES`` names each under
``/api/session/`` (Localite's carry a time stamp, so the web names are fixed ones and the
download keeps Localite's own name).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from navapp.session import bids, brainsight, localite
from navapp.session.exports import (
    pulses_csv,
    pulses_json,
    targets_csv,
    targets_json,
    write_files,
)
from navapp.session.spaces import TEMPLATE_SPACE
from navapp.session.state import SessionState

Build = Callable[[SessionState, str], tuple[str, str]]  # (state, mri_space) -> (name, text)


def _fixed(name: str, text: Callable[[SessionState, str], str]) -> Build:
    return lambda st, space: (name, text(st, space))


def _localite(which: int, text: Callable[[SessionState, str], str]) -> Build:
    return lambda st, space: (localite.file_names(st)[which], text(st, space))


def _json(obj: object) -> str:
    return json.dumps(obj, indent=1)


# Each format's files: its name under /api/session/ and how it is built (the file's own
# name and text, from a state and its MRI space).
FORMAT_FILES: dict[str, tuple[tuple[str, Build], ...]] = {
    "navapp": (
        (
            "targets.csv",
            _fixed("targets.csv", lambda st, sp: targets_csv(st.targets, st.active_id, sp)),
        ),
        (
            "targets.json",
            _fixed(
                "targets.json", lambda st, sp: _json(targets_json(st.targets, st.active_id, sp))
            ),
        ),
        ("pulses.csv", _fixed("pulses.csv", pulses_csv)),
        ("pulses.json", _fixed("pulses.json", lambda st, sp: _json(pulses_json(st, sp)))),
    ),
    "brainsight": (("brainsight.txt", _fixed("brainsight.txt", brainsight.brainsight_text)),),
    "localite": (
        ("localite-instrument-markers.xml", _localite(0, localite.instrument_markers_xml)),
        ("localite-trigger-markers.xml", _localite(1, localite.trigger_markers_xml)),
    ),
    "bids": (
        ("events.tsv", _fixed("events.tsv", lambda st, sp: bids.events_tsv(st))),
        ("events.json", _fixed("events.json", lambda st, sp: _json(bids.events_json(sp)))),
    ),
}
FORMATS = tuple(FORMAT_FILES)
WEB_FILES: dict[str, Build] = {web: b for files in FORMAT_FILES.values() for web, b in files}


def export_files(state: SessionState, fmt: str, mri_space: str = TEMPLATE_SPACE) -> dict[str, str]:
    """The files of one format, name -> text."""
    if fmt not in FORMAT_FILES:
        raise ValueError(f"format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    return dict(build(state, mri_space) for _, build in FORMAT_FILES[fmt])


def write_session_exports(
    state: SessionState, folder: Path, formats: tuple[str, ...], mri_space: str = TEMPLATE_SPACE
) -> list[Path]:
    """The files of each format, written atomically into ``folder``."""
    files: dict[str, str] = {}
    for fmt in formats:
        files |= export_files(state, fmt, mri_space)
    return write_files(files, folder)
