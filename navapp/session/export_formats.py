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
    navapp_files,
    pulses_csv,
    pulses_json,
    targets_csv,
    targets_json,
    write_files,
)
from navapp.session.spaces import TEMPLATE_SPACE
from navapp.session.state import SessionState

FORMATS = ("navapp", "brainsight", "localite", "bids")


def export_files(state: SessionState, fmt: str, mri_space: str = TEMPLATE_SPACE) -> dict[str, str]:
    """The files of one format, name -> text."""
    if fmt == "navapp":
        return navapp_files(state, mri_space)
    if fmt == "brainsight":
        return {"brainsight.txt": brainsight.brainsight_text(state, mri_space)}
    if fmt == "localite":
        im, tm = localite.file_names(state)
        return {
            im: localite.instrument_markers_xml(state, mri_space),
            tm: localite.trigger_markers_xml(state, mri_space),
        }
    if fmt == "bids":
        return {
            "events.tsv": bids.events_tsv(state),
            "events.json": json.dumps(bids.events_json(mri_space), indent=1),
        }
    raise ValueError(f"format: expected one of {', '.join(FORMATS)}, got {fmt!r}")


def write_session_exports(
    state: SessionState, folder: Path, formats: tuple[str, ...], mri_space: str = TEMPLATE_SPACE
) -> list[Path]:
    """The files of each format, written atomically into ``folder``."""
    files: dict[str, str] = {}
    for fmt in formats:
        files |= export_files(state, fmt, mri_space)
    return write_files(files, folder)


Build = Callable[[SessionState, str], tuple[str, str]]  # (state, mri_space) -> (name, text)


def _fixed(name: str, text: Callable[[SessionState, str], str]) -> Build:
    return lambda st, space: (name, text(st, space))


def _localite(which: int, text: Callable[[SessionState, str], str]) -> Build:
    return lambda st, space: (localite.file_names(st)[which], text(st, space))


# /api/session/<name> -> (download name, text) of a state and its MRI space.
WEB_FILES: dict[str, Build] = {
    "targets.csv": _fixed("targets.csv", lambda st, sp: targets_csv(st.targets, st.active_id, sp)),
    "targets.json": _fixed(
        "targets.json", lambda st, sp: json.dumps(targets_json(st.targets, st.active_id, sp))
    ),
    "pulses.csv": _fixed("pulses.csv", pulses_csv),
    "pulses.json": _fixed("pulses.json", lambda st, sp: json.dumps(pulses_json(st, sp))),
    "brainsight.txt": _fixed("brainsight.txt", brainsight.brainsight_text),
    "localite-instrument-markers.xml": _localite(0, localite.instrument_markers_xml),
    "localite-trigger-markers.xml": _localite(1, localite.trigger_markers_xml),
    "events.tsv": _fixed("events.tsv", lambda st, sp: bids.events_tsv(st)),
    "events.json": _fixed("events.json", lambda st, sp: json.dumps(bids.events_json(sp), indent=1)),
}
