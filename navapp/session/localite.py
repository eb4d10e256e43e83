"""Localite-style XML: instrument markers (targets) and trigger markers (pulses), and the
instrument-marker reader.

Built after Localite TMS Navigator's own files as kept in simnibs's test data
(``simnibs/_internal_resources/testing_files/nnav_testdata/localite/.../
RAS_InstrumentMarker20170316160859032.xml`` and ``TriggerMarkers_Coil0_*.xml``), the
reader and writer in simnibs ``simnibs/utils/nnav.py`` (``localite``) and its
``docs/documentation/neuronavigation/localite.rst`` (file names, ``recordingTime`` in ms
from the start, untracked pulses). ``Matrix4D dataRC`` is row R, column C of a 4x4 in mm;
``coordinateSpace`` ``RAS`` (written) or ``LPS`` (read: x and y flipped). Coil axes:
Localite's x points into the head, its y away from the handle (``spaces.C_LOCALITE``).
An instrument marker is a coil position, so a target is written as the coil on target
(centre on its entry point); a trigger marker of a pulse with no tracked coil holds the
identity, as Localite's own files do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime
from xml.parsers import expat
from xml.sax.saxutils import quoteattr

import numpy as np

from navapp import __version__
from navapp.session.pulse_fields import pulse_extras, pulse_T_mri_coil, pulse_unix
from navapp.session.spaces import (
    C_LOCALITE,
    FRAME_TEXT,
    LPS_FROM_RAS,
    from_vendor_mm,
    rotation_problem,
    to_vendor_mm,
)
from navapp.session.state import SessionState
from navapp.session.targets_import import PoseTarget, TargetImportError
from navapp.targeting import coil_pose_for_target

XML_HEAD = '<?xml version="1.0" encoding="UTF-8"?>\n'
RESPONSES = (  # id, name, unit, min, max: the newer files' response channels
    ("mepAmplitude", "MEP amplitude", "uV", -51200.0, 51200.0),
    ("mepMaxTime", "MEP latency", "uS", 0.0, 1e6),
    ("amplitudeA", "Amplitude A", "%", 0.0, 100.0),
)


def file_stamp(t_unix: float | None) -> str:
    """Localite's 17-digit time stamp (date, time, ms) of a session start."""
    when = datetime.fromtimestamp(t_unix or 0.0).astimezone()
    return when.strftime("%Y%m%d%H%M%S") + f"{when.microsecond // 1000:03d}"


def file_names(state: SessionState) -> tuple[str, str]:
    """``InstrumentMarker<stamp>.xml`` and ``TriggerMarkers_Coil0_<stamp>.xml``, the names
    Localite gives them (and simnibs's reader tells them apart by)."""
    stamp = file_stamp(state.created_s)
    return f"InstrumentMarker{stamp}.xml", f"TriggerMarkers_Coil0_{stamp}.xml"


def _matrix(M_mm: np.ndarray, indent: str) -> str:
    cells = " ".join(f'data{r}{c}="{float(M_mm[r, c])!r}"' for r in range(4) for c in range(4))
    return f"{indent}<Matrix4D {cells}/>\n"


def _comment(mri_space: str) -> str:
    return (
        f"    <!--Written by navapp {__version__}. Positions in mm, RAS: the "
        f"{FRAME_TEXT[mri_space].replace('--', '-')}.-->\n"
    )


def instrument_markers_xml(state: SessionState, mri_space: str) -> str:
    """The targets as an ``InstrumentMarkerList``: the coil on each target."""
    out = [XML_HEAD, '<InstrumentMarkerList coordinateSpace="RAS">\n', _comment(mri_space)]
    for i, (tid, t) in enumerate(state.targets.items()):
        M = to_vendor_mm(coil_pose_for_target(t), C_LOCALITE)
        selected = "true" if tid == state.active_id else "false"
        out += [
            f'    <InstrumentMarker alwaysVisible="false" index="{i}" selected="{selected}">\n',
            f'        <Marker additionalInformation="" color="#ff0000" '
            f'description={quoteattr(t.name)} set="true">\n',
            _matrix(M, "            "),
            "        </Marker>\n",
            "    </InstrumentMarker>\n",
        ]
    out.append("</InstrumentMarkerList>\n")
    return "".join(out)


def _response(v: object, scale: float = 1.0) -> str:
    if v is None or isinstance(v, bool):
        return "NaN"
    f = float(v) * scale  # type: ignore[arg-type]
    return repr(f) if math.isfinite(f) else "NaN"


def trigger_markers_xml(state: SessionState, mri_space: str) -> str:
    """The pulses as a ``TriggerMarkerList`` (``recordingTime`` in ms from the session
    start; MEP amplitude, latency and intensity as response values, NaN when absent)."""
    t0 = state.created_s
    start = "" if t0 is None else datetime.fromtimestamp(t0).astimezone().strftime("%H:%M:%S.%f")
    out = [
        XML_HEAD,
        f'<TriggerMarkerList coordinateSpace="RAS" isOnlineReading="false" '
        f'startTime="{start[:11]}">\n',
        _comment(mri_space),
        '    <ResponseParameters selectedResponseChannel="0">\n',
    ]
    for rid, name, unit, lo, hi in RESPONSES:
        out.append(
            f'        <responseDescription id="{rid}" maxValue="{hi!r}" minValue="{lo!r}" '
            f'name="{name}" unit="{unit}"/>\n'
        )
    out.append("    </ResponseParameters>\n")
    for p in state.pulses:
        ev = p.event
        x = pulse_extras(ev)
        T = pulse_T_mri_coil(ev)
        M = np.eye(4) if T is None else to_vendor_mm(T, C_LOCALITE)
        ms = 0 if t0 is None else max(0, round((pulse_unix(p) - t0) * 1e3))
        values = {
            "mepAmplitude": _response(x["mep_amplitude_uv"]),
            "mepMaxTime": _response(x["mep_latency_ms"], 1e3),
            "amplitudeA": _response(x["intensity_pct_mso"]),
        }
        out += [
            f'    <TriggerMarker color="#ffafaf" description={quoteattr(ev.label)} '
            f'recordingTime="{ms}" selected="false" set="{"false" if T is None else "true"}" '
            'visibility="true">\n',
            "        <ResponseValues>\n",
            *(f'            <Value key="{k}" response="{v}"/>\n' for k, v in values.items()),
            "        </ResponseValues>\n",
            _matrix(M, "        "),
            "    </TriggerMarker>\n",
        ]
    out.append("</TriggerMarkerList>\n")
    return "".join(out)


# ---- reading instrument markers ---------------------------------------------------------
@dataclass
class Node:
    """An XML element with the line it starts on (ElementTree keeps no line numbers)."""

    tag: str
    attrs: dict[str, str]
    line: int
    children: list[Node] = field(default_factory=list)

    def find(self, tag: str) -> Node | None:
        return next((c for c in self.children if c.tag == tag), None)


def parse_xml(text: str, where: str) -> Node:
    """The element tree of ``text``; a DTD or entity declaration is refused (no entity
    expansion, so a small file cannot grow into a huge one)."""
    parser = expat.ParserCreate()
    stack: list[Node] = []
    roots: list[Node] = []

    def start(tag: str, attrs: dict[str, str]) -> None:
        node = Node(tag, attrs, parser.CurrentLineNumber)
        (stack[-1].children if stack else roots).append(node)
        stack.append(node)

    def end(tag: str) -> None:
        stack.pop()

    def refuse(*args: object) -> None:
        raise TargetImportError(
            f"{where}: line {parser.CurrentLineNumber}: a DTD or entity declaration (not accepted)"
        )

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.StartDoctypeDeclHandler = refuse
    parser.EntityDeclHandler = refuse
    try:
        parser.Parse(text.lstrip("\ufeff"), True)
    except expat.ExpatError as e:
        raise TargetImportError(
            f"{where}: line {e.lineno}: not well-formed XML ({expat.ErrorString(e.code)})"
        ) from None
    return roots[0]


SPACES = {"RAS": "mri", "LPS": "mri", "MNI": "mni152"}
OTHER_LISTS = {
    "TriggerMarkerList": "trigger markers (pulses)",
    "EntryTargetList": "entry and target points",
}


def _root(text: str, where: str, tag: str) -> tuple[Node, str]:
    """The document's root, which must be a ``tag``, and its space."""
    root = parse_xml(text, where)
    if root.tag != tag:
        what = OTHER_LISTS.get(root.tag, f"a <{root.tag[:40]}> document")
        raise TargetImportError(f"{where}: line {root.line}: {what}; expected <{tag}>")
    cs = root.attrs.get("coordinateSpace", "").upper()
    if cs not in SPACES:
        raise TargetImportError(
            f"{where}: line {root.line}, {tag} coordinateSpace: expected RAS, LPS or MNI, "
            f"got {cs!r:.20}"
        )
    return root, cs


def _pose(matrix: Node | None, cs: str, at: str) -> np.ndarray | None:
    """The navapp pose (metres, RAS, navapp axes) of a ``Matrix4D``; None when it is empty
    (the identity or zeros: an untracked coil)."""
    if matrix is None:
        raise TargetImportError(f"{at}: no Matrix4D")
    M = np.empty((4, 4))
    for r in range(4):
        for c in range(4):
            raw = matrix.attrs.get(f"data{r}{c}")
            try:
                M[r, c] = float(raw)  # type: ignore[arg-type]
            except (TypeError, ValueError):
                got = "missing" if raw is None else f"got {raw!r:.40}"
                raise TargetImportError(
                    f"{at}, Matrix4D data{r}{c}: expected a number, {got}"
                ) from None
    if not np.all(np.isfinite(M)):
        raise TargetImportError(f"{at}, Matrix4D: not finite")
    if np.allclose(M, np.eye(4)) or np.allclose(M[:3], 0.0):
        return None
    problem = rotation_problem(M[:3, :3])
    if problem:
        raise TargetImportError(f"{at}, Matrix4D data00..data22: {problem}")
    if cs == "LPS":
        M = np.block([[LPS_FROM_RAS, np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]]) @ M
    return from_vendor_mm(M, C_LOCALITE)


def read_instrument_markers(text: str, where: str) -> tuple[str, list[PoseTarget]]:
    """The markers of a Localite ``InstrumentMarkerList``: its space (``mri``, LPS turned
    into RAS, or ``mni152``) and one ``PoseTarget`` per marker (the coil centre as origin)."""
    root, cs = _root(text, where, "InstrumentMarkerList")
    poses = []
    for k, im in enumerate(c for c in root.children if c.tag == "InstrumentMarker"):
        at = f"{where}: line {im.line}, InstrumentMarker {k + 1}"
        marker = im.find("Marker")
        if marker is None:
            raise TargetImportError(f"{at}: no Marker")
        name = " ".join(marker.attrs.get("description", "").split()) or f"marker {k + 1}"
        T = _pose(marker.find("Matrix4D"), cs, at)
        if T is None:
            raise TargetImportError(f"{at}, Matrix4D: empty (an untracked coil), no position")
        poses.append(PoseTarget(name, T[:3, 3], T[:3, 2], T[:3, 0], at))
    if not poses:
        raise TargetImportError(f"{where}: line {root.line}: no InstrumentMarker elements")
    return SPACES[cs], poses


def read_trigger_markers(
    text: str, where: str
) -> tuple[str, list[tuple[str, float | None, np.ndarray | None]]]:
    """The pulses of a ``TriggerMarkerList``: its space and each marker's description,
    ``recordingTime`` (ms) and coil pose (``T_mri_coil`` in metres; None if untracked)."""
    root, cs = _root(text, where, "TriggerMarkerList")
    out = []
    for k, tm in enumerate(c for c in root.children if c.tag == "TriggerMarker"):
        at = f"{where}: line {tm.line}, TriggerMarker {k + 1}"
        raw = tm.attrs.get("recordingTime")
        try:
            ms = None if raw is None else float(raw)
        except ValueError:
            raise TargetImportError(
                f"{at}, recordingTime: expected a number, got {raw!r:.40}"
            ) from None
        out.append((tm.attrs.get("description", ""), ms, _pose(tm.find("Matrix4D"), cs, at)))
    return SPACES[cs], out
