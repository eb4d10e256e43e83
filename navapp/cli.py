"""`navapp demo | run | simulate | track | register | calibrate | print-tags | bench ...`.

Errors a user can fix (``navapp.errors.UserError``: a bad rig.json, a missing folder, an
output that cannot be written) print one line naming the file and field, and exit with
status 2; no traceback. ``main`` is the one place that catches them, for every command.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import io
import json
import sys
import tempfile
from pathlib import Path

from navapp import atomicio
from navapp.cli_options import add_detector_option
from navapp.errors import UserError

PRESETS = (
    "paper",
    "static",
    "hard",
    "noextrinsics",
    "registration",
    "coilpivot",
    "coilhandle",
    "unsync",
    "unsync-sync",
    "paper-multitag",
    "six",
)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from navapp.progress import Bar
    from navapp.sim import simulate

    with Bar(args.frames, "simulate") as bar:
        simulate(
            Path(args.out), args.preset, args.frames, args.seed, on_frame=lambda _f: bar.update()
        )
    print(f"wrote {args.frames} frames of preset {args.preset!r} to {args.out}")
    return 0


def _cmd_track(args: argparse.Namespace) -> int:
    from navapp.navigation import load_registration
    from navapp.offline import offline_pipeline, prepare_rig, track_to_file

    atomicio.check_writable(args.out)  # before minutes of tracking, not after
    T_head_mri = load_registration(args.registration) if args.registration else None
    anatomy = None
    if not args.no_anatomy:
        from navapp.anatomy import Anatomy

        anatomy = Anatomy.load_template()
    filter_still = args.filter == "still" if args.filter else args.fusion == "joint"
    rig = prepare_rig(Path(args.rec), args.detector)
    pipeline = offline_pipeline(
        rig,
        anatomy,
        T_head_mri,
        detector=args.detector,
        fusion=args.fusion,
        use_roi=not args.no_roi,
        filter_still=filter_still,
    )
    summary = track_to_file(args.rec, args.out, pipeline, progress=not args.quiet)
    for line in summary.lines():
        print(line)
    if summary.frames == 0 or not any(summary.frames_with.values()):
        print(f"error: {args.rec}: no body could be tracked in any frame", file=sys.stderr)
        return 1
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from navapp.bench import run_tracking_bench

    if args.json:
        atomicio.check_writable(args.json)
    out = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="navapp-bench-"))
    report = run_tracking_bench(
        out,
        presets=args.presets.split(","),
        frames=args.frames,
        seed=args.seed,
        detectors=args.detectors.split(","),
    )
    print(report.table())
    if args.json:
        atomicio.write_text(args.json, json.dumps(report.to_json(), indent=1))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    if args.terminal:
        from navapp.demo import run_terminal_demo

        return run_terminal_demo(frames=args.frames, seed=args.seed)
    from navapp.server.launch import run_demo

    emg, mep = _emg_options(args)
    return run_demo(
        args.host,
        args.port,
        tls=args.tls,
        seed=args.seed,
        image_scale=args.image_scale,
        loop_s=args.loop_s,
        unity_port=args.unity_port,
        igtl_port=args.igtl_port,
        allow_hosts=tuple(args.allow_host),
        igtl_host=args.igtl_host,
        session_dir=args.session,
        lab=lab_options(args),
        device=args.device,
        emg=emg,
        mep=mep,
        lab_sim=args.lab_sim,
    )


def _cmd_run(args: argparse.Namespace) -> int:
    from navapp.server.launch import run_site

    emg, mep = _emg_options(args)
    return run_site(
        Path(args.config),
        args.host,
        args.port,
        tls=args.tls,
        unity_port=args.unity_port,
        igtl_port=args.igtl_port,
        allow_hosts=tuple(args.allow_host),
        igtl_host=args.igtl_host,
        lab=lab_options(args),
        emg=emg,
        mep=mep,
    )


def _emg_options(args: argparse.Namespace) -> tuple[object, object]:
    """The EMG stream (``EmgSpec`` or None) and the MEP settings of the command line,
    checked before anything starts."""
    from navapp.lab.emg import EmgSpec
    from navapp.motor import MepSettings, MepSettingsError, parse_window_ms

    settings = MepSettings(window_ms=parse_window_ms(args.mep_window_ms))
    if args.emg_channel < 0:
        raise MepSettingsError(f"--emg-channel: expected 0 or more, got {args.emg_channel}")
    if args.emg_lsl is None:
        return None, settings
    name, by_type = args.emg_lsl, args.emg_lsl.startswith("type=")
    if by_type:
        name = name[len("type=") :]
    if not name:
        raise MepSettingsError("--emg-lsl: expected an LSL stream name (or type=TYPE)")
    return EmgSpec(name, args.emg_channel, by_type), settings


def _cmd_export_session(args: argparse.Namespace) -> int:
    from navapp.session import FORMATS, open_session, write_session_exports

    state = open_session(args.dir)
    for problem in state.problems:
        print(f"warning: {problem}", file=sys.stderr)
    chosen = args.format or ["navapp"]
    formats = FORMATS if "all" in chosen else tuple(dict.fromkeys(chosen))
    for path in write_session_exports(state, Path(args.out or args.dir), formats):
        print(f"wrote {path}")
    return 0


def _add_serve_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="interface (other than loopback: token)")
    p.add_argument("--port", type=int, default=8080, help="the one port of the web front door")
    p.add_argument("--tls", action="store_true", help="https with a self-signed certificate")
    p.add_argument("--unity-port", type=int, default=5005, help="Unity stream (5005); 0: off")
    p.add_argument("--igtl-port", type=int, default=18944, help="OpenIGTLink (18944); 0: off")
    p.add_argument(
        "--allow-host",
        action="append",
        default=[],
        metavar="NAME",
        help="a host name the browser may use for this server (besides its address and "
        "localhost), e.g. navpc.local; repeat for more",
    )
    p.add_argument(
        "--igtl-host",
        metavar="ADDR",
        help="interface for OpenIGTLink, which has no authentication (default: --host on "
        "loopback, else 127.0.0.1: only this machine)",
    )


def _add_lab_options(p: argparse.ArgumentParser) -> None:
    """In the lab (README): pulses from the stimulator, LSL streams out, the EMG in."""
    p.add_argument(
        "--trigger-serial",
        metavar="PORT",
        help="serial port of a trigger box on the stimulator's trigger-out (/dev/ttyACM0, COM3): "
        "each pulse is logged with the coil pose at its time",
    )
    p.add_argument("--trigger-baud", type=int, default=115200, help="its baud rate (115200)")
    p.add_argument(
        "--trigger-byte",
        default="any",
        help="what is a pulse: any (every byte), line (every line, its text the label), "
        "one character (T) or a byte value (0x01)",
    )
    p.add_argument(
        "--trigger-latency-ms",
        type=float,
        default=0.0,
        help="the box's delay from the pulse to its byte, subtracted from the arrival time",
    )
    p.add_argument(
        "--trigger-lsl",
        metavar="NAME",
        help="an LSL marker stream (its name or type) whose markers are pulses",
    )
    p.add_argument(
        "--lsl-out",
        action="store_true",
        help="publish navapp-poses, navapp-stimulation and navapp-pulses on LSL",
    )
    p.add_argument(
        "--emg-lsl",
        metavar="NAME",
        help="EMG amplifier's LSL stream, by name (or type=EMG: the first stream of that "
        "type): every pulse gets its MEP",
    )
    p.add_argument(
        "--mep-window-ms",
        default="15,50",
        metavar="START,END",
        help="MEP window after the pulse, ms (default 15,50)",
    )
    p.add_argument("--emg-channel", type=int, default=0, help="EMG channel (from 0; default 0)")


def lab_options(args: argparse.Namespace):
    """``LabOptions`` of the command line (bad values: one line naming the option)."""
    from navapp.lab import LabOptions, SerialSettings, parse_trigger_byte

    serial = None
    if args.trigger_serial:
        serial = SerialSettings(
            args.trigger_serial,
            args.trigger_baud,
            parse_trigger_byte(args.trigger_byte),
            args.trigger_latency_ms / 1000.0,
        )
    return LabOptions(serial, args.trigger_lsl, args.lsl_out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="navapp", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="render a synthetic multi-camera recording with truth")
    s.add_argument("out", help="output recording folder")
    s.add_argument(
        "--preset", choices=PRESETS, default="paper", help="scene and motion (see the README)"
    )
    s.add_argument("--frames", type=int, default=60, help="frame sets to render")
    s.add_argument("--seed", type=int, default=0, help="random seed of motion, noise and clutter")
    s.set_defaults(func=_cmd_simulate)

    t = sub.add_parser("track", help="track a recording folder into poses.jsonl")
    t.add_argument("rec", help="recording folder (rig.json, frames.csv, <camera>/NNNNNN.jpg)")
    t.add_argument("--out", required=True, help="output JSON-lines file")
    t.add_argument(
        "--fusion",
        choices=("joint", "paper"),
        default="joint",
        help="joint: all corners of all views in one robust fit; paper: per-view poses, "
        "inverse-variance weighted",
    )
    add_detector_option(t)
    t.add_argument(
        "--filter",
        choices=("still", "none"),
        help="average the coil-in-head pose while it is still (default: still for joint "
        "fusion, none for paper fusion, which reproduces the paper's pipeline)",
    )
    t.add_argument(
        "--registration", help='JSON file {"T_head_mri": 4x4} (default: identity, template)'
    )
    t.add_argument(
        "--no-anatomy", action="store_true", help="skip the stimulation point (no brain mesh)"
    )
    t.add_argument("--no-roi", action="store_true", help="search full frames every frame")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_cmd_track)

    b = sub.add_parser("bench", help="benchmarks that print their figures")
    bsub = b.add_subparsers(dest="bench", required=True)
    bt = bsub.add_parser("tracking", help="accuracy, precision, coverage and speed of tracking")
    bt.add_argument(
        "--presets", default="paper,static,hard,noextrinsics", help="comma-separated presets"
    )
    bt.add_argument("--frames", type=int, default=90, help="frame sets per recording")
    bt.add_argument("--seed", type=int, default=1, help="random seed of the recordings")
    bt.add_argument("--detectors", default="apriltag,opencv", help="comma-separated detectors")
    bt.add_argument("--workdir", help="where to render the recordings (default: a temp folder)")
    bt.add_argument("--json", help="also write the figures to this JSON file")
    bt.set_defaults(func=_cmd_bench)
    from navapp.cli_reports import add_bench_paper_parser, add_qa_parser

    add_bench_paper_parser(bsub)
    add_qa_parser(sub)

    d = sub.add_parser("demo", help="run the whole system on the simulated rig (no camera)")
    _add_serve_options(d)
    d.add_argument("--terminal", action="store_true", help="print tracking in the terminal")
    d.add_argument("--frames", type=int, default=90, help="frames of the terminal demo")
    d.add_argument("--seed", type=int, default=1, help="random seed of the simulated rig")
    d.add_argument("--image-scale", type=float, default=0.5, help="simulated camera resolution")
    d.add_argument("--loop-s", type=float, default=8.0, help="length of the simulated clip")
    d.add_argument(
        "--session",
        help="session folder: journal of targets, registration and pulses; restored when "
        "it exists (default: a fresh temporary folder)",
    )
    _add_lab_options(d)
    d.add_argument(
        "--device",
        choices=("sim",),
        help="sim: a simulated handheld camera moving around the head, for the device page "
        "(/camera?source=sim) without a phone",
    )
    d.add_argument(
        "--lab-sim",
        action="store_true",
        help="a simulated stimulator and EMG amplifier (LSL outlets): a pulse every 2-4 s "
        "with an MEP that depends on the distance from a hidden hotspot",
    )
    d.set_defaults(func=_cmd_demo)

    r = sub.add_parser("run", help="run the system on the cameras of a site configuration")
    r.add_argument(
        "--config",
        required=True,
        help="site.toml: rig, cameras, session, registration, devices (docs/site.example.toml)",
    )
    _add_serve_options(r)
    _add_lab_options(r)
    r.set_defaults(func=_cmd_run)

    x = sub.add_parser(
        "export-session",
        help="targets and pulses of a session folder as CSV and JSON, or for Brainsight, "
        "Localite and BIDS",
    )
    x.add_argument("dir", help="session folder (session.jsonl)")
    x.add_argument("--out", help="where to write (default: the session folder)")
    x.add_argument(
        "--format",
        action="append",
        choices=("navapp", "brainsight", "localite", "bids", "all"),
        help="navapp: targets/pulses .csv/.json (the default); brainsight: brainsight.txt; "
        "localite: InstrumentMarker<time>.xml and TriggerMarkers_Coil0_<time>.xml; bids: "
        "events.tsv and events.json; all: every one. Repeat to write several; MRI space: "
        "the template brain's (MNI305), the only brain navapp loads",
    )
    x.set_defaults(func=_cmd_export_session)

    from navapp.cli_calibrate import add_calibrate_parser, add_print_parser

    add_calibrate_parser(sub)
    add_print_parser(sub)
    from navapp.cli_register import add_register_parser

    add_register_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    # Native code (OpenCV, AprilTag, libjpeg-turbo) runs in threads: if it ever crashes,
    # leave a Python traceback of every thread rather than a bare "Segmentation fault".
    with contextlib.suppress(io.UnsupportedOperation, AttributeError, ValueError):
        faulthandler.enable()  # needs a real stderr (not one captured in memory)
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UserError as e:  # a WriteError too: it names its file
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file or folder that cannot be read or written, a port in use
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def os_error_line(e: OSError) -> str:
    """``<file>: <reason>``, or the error's own text when it names no file."""
    if e.filename is None:
        return str(e)
    return f"{e.filename}: {e.strerror or e}"


if __name__ == "__main__":
    sys.exit(main())
