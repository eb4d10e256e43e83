"""`navapp register REC --out registration.json`: the template brain registered to the head.

Tracks the frames of the recording's digitization steps (``REC/session.json``: pivot,
fiducials, scalp sweep), runs ``navapp.anatomy.digitize.register_digitization`` and writes
``{"T_head_mri": 4x4, "fre_mm": {...}, "icp_rms_mm": ..., "tip_pointer": [...], ...}``,
which ``navapp track REC --registration registration.json`` reads. The output file is
written only when the whole chain succeeded, so a failed digitization leaves a previous
registration in place.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from navapp.anatomy.digitize import (
    COIL,
    DigitizationLogError,
    load_digitization_log,
    poses_from_jsonl,
    poses_from_results,
    register_digitization,
)
from navapp.cli_options import add_detector_option
from navapp.config import RigError
from navapp.jsonio import read_json
from navapp.navigation import RegistrationFileError

DIGITIZATION_KINDS = ("pivot", "fiducial", "scalp")


def _tip_from(path: str) -> np.ndarray:
    """``tip_pointer`` of an earlier registration file (a pointer calibrated before)."""
    p = Path(path)
    data = read_json(p, RegistrationFileError)
    try:
        tip = np.asarray(data["tip_pointer"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise RegistrationFileError(f"{p}: tip_pointer: expected [x, y, z] in metres") from None
    if tip.shape != (3,) or not np.all(np.isfinite(tip)):
        raise RegistrationFileError(
            f"{p}: tip_pointer: expected 3 finite numbers, got shape {tip.shape}"
        )
    return tip


def _cmd_register(args: argparse.Namespace) -> int:
    """Errors a user can fix are caught by ``navapp.cli.main`` (one line, status 2)."""
    from navapp.anatomy import Anatomy
    from navapp.atomicio import check_writable
    from navapp.offline import iter_track, offline_pipeline, prepare_rig
    from navapp.progress import progress
    from navapp.recording import Recording
    from navapp.report.document import prepare_out_dir

    check_writable(args.out)  # before the tracking, not after
    if args.report:
        prepare_out_dir(args.report)
    rec = Recording.open(args.rec)
    steps = load_digitization_log(args.session or Path(args.rec) / "session.json")
    tool = args.pointer
    if tool == "auto":
        tool = "pointer" if "pointer" in rec.rig.bodies else COIL
        if tool == COIL:
            print("rig.json has no 'pointer' body: digitizing with the coil's centre")
    if tool not in rec.rig.bodies:
        raise RigError(
            f"{Path(args.rec) / 'rig.json'}: bodies: no {tool!r} "
            f"(bodies: {', '.join(rec.rig.bodies)})"
        )
    tip = _tip_from(args.tip_from) if args.tip_from else None
    t0 = time.perf_counter()
    if args.poses:
        poses = poses_from_jsonl(args.poses)
    else:
        wanted = {f for s in steps if s.kind in DIGITIZATION_KINDS for f in s.frames}
        sub = replace(rec, frames=[fr for fr in rec.frames if fr.index in wanted])
        if not sub.frames:
            raise DigitizationLogError(f"{args.rec}: no recorded frame lies in a digitization step")
        rig = prepare_rig(args.rec, args.detector)
        states = iter_track(sub, offline_pipeline(rig, detector=args.detector))
        tracked = progress(states, len(sub.frames), "register: track")
        poses = poses_from_results(st.result for st in tracked)
    t1 = time.perf_counter()
    anatomy = Anatomy.load_template()
    result = register_digitization(
        poses, steps, anatomy, tool=tool, scaling=args.scaling, tip_tool=tip
    )
    t2 = time.perf_counter()
    result.write(args.out)
    for line in result.summary_lines():
        print(line)
    if args.report:
        from navapp.report.document import write_report
        from navapp.report.pictures import registration_report

        write_report(registration_report(result, "navapp register " + args.rec), args.report)
        print(f"wrote the report to {args.report}")
    print(
        f"tracking {t1 - t0:.1f} s ({len(poses)} frames), registration {t2 - t1:.2f} s; "
        f"wrote {args.out}"
    )
    return 0


def add_register_parser(sub: argparse._SubParsersAction) -> None:
    """``navapp register``: one call in ``cli.build_parser``."""
    r = sub.add_parser("register", help="register the template brain from a recorded digitization")
    r.add_argument("rec", help="recording folder with session.json (pivot, fiducials, scalp)")
    r.add_argument("--out", required=True, help='output JSON {"T_head_mri": 4x4, ...}')
    r.add_argument(
        "--scaling",
        choices=("none", "isotropic", "anisotropic"),
        default="isotropic",
        help="scale the template to the head (default: isotropic)",
    )
    r.add_argument(
        "--pointer",
        default="auto",
        help="body that digitizes: a stylus body of rig.json, or 'coil' for the coil's "
        "centre (default: 'pointer' if rig.json has it, else the coil)",
    )
    r.add_argument("--session", help="digitization log (default: REC/session.json)")
    r.add_argument("--poses", help="use this `navapp track` output instead of tracking")
    r.add_argument(
        "--tip-from", help="take tip_pointer from an earlier registration file (no pivot)"
    )
    add_detector_option(r)
    r.add_argument(
        "--report",
        metavar="DIR",
        help="also write report.html, report.json and PNGs: the scalp points coloured by "
        "their distance to the registered scalp, the per-fiducial errors",
    )
    r.set_defaults(func=_cmd_register)
