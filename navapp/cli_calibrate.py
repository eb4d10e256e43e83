"""`navapp calibrate intrinsics | apply | extrinsics | layout | coil-centre | check`,
`navapp print-tags`, `navapp print-board`.

The IO shell around ``navapp.calibration`` and ``navapp.printkit``: reads image folders,
videos and recordings, writes files, prints figures. Errors a user can fix (no board in the
images, a board of another size, a calibration of another resolution, a tag that does not
fit the page) print one line naming the file and exit with status 2 (``navapp.cli.main``
catches them). Outputs are checked before the work starts, and written atomically.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Collection, Iterator
from dataclasses import replace
from pathlib import Path

import cv2

from navapp.atomicio import check_writable
from navapp.calibration.boards import BOARD_KINDS, BoardSpec, print_board
from navapp.calibration.camera_check import check_extrinsics
from navapp.calibration.extrinsics import (
    calibration_record,
    collect_detections,
    estimate_extrinsics,
    spread_frames,
)
from navapp.calibration.intrinsics import (
    DEFAULT_MAX_VIEWS,
    CalibrationError,
    FrameSource,
    Image,
    calibrate_intrinsics,
    check_output_path,
    load_intrinsics,
    save_calibration,
)
from navapp.calibration.layout import coil_centre_from_pivot, estimate_layout
from navapp.coilmesh import MULTI_TAG_COIL, CoilSpec
from navapp.config import Rig, RigError, load_rig, save_rig
from navapp.printkit import (
    DEFAULT_DPI,
    PAGE_SIZES_MM,
    PrintError,
    parse_ids,
    print_coil_kit,
    print_device_kit,
    print_tags,
)
from navapp.recording import Recording

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
VIDEO_FRAMES_EXAMINED = 300  # a video is subsampled to about this many frames by default


# ---------------------------------------------------------------- frame sources


def image_files_source(files: list[Path], where: str) -> FrameSource:
    """These images in the given order, read as grey; named by file name when unique."""
    if not files:
        raise CalibrationError(f"{where}: no images ({', '.join(IMAGE_SUFFIXES)})")
    unique = len({p.name for p in files}) == len(files)
    named = [(p.name if unique else str(p), p) for p in files]

    def frames(wanted: Collection[str] | None) -> Iterator[tuple[str, Image]]:
        for name, p in named:
            if wanted is not None and name not in wanted:
                continue
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise CalibrationError(f"{p}: cannot read as an image")
            yield name, img

    return frames


def image_folder_source(folder: Path) -> FrameSource:
    """The folder's images in name order.

    A folder holding a stereo pair's images (``left*`` and ``right*``, as OpenCV's
    samples name them) is two cameras: calibrating them together would be wrong, so
    the left camera's images are used, and a line says so.
    """
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    left = [p for p in files if p.name.lower().startswith("left")]
    right = [p for p in files if p.name.lower().startswith("right")]
    if left and right and len(left) + len(right) == len(files):
        print(
            f"{folder}: holds a stereo pair (left*, right*): calibrating the left camera; "
            f"pass '{folder}/right*' for the other",
            file=sys.stderr,
        )
        files = left
    return image_files_source(files, str(folder))


def video_source(path: Path, every: int = 0) -> FrameSource:
    """Every ``every``-th frame of a video (default: about 300 frames in all), named
    ``video.mp4#000123``; frames are decoded only when they are used."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise CalibrationError(f"{path}: neither an image folder nor a video OpenCV can read")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    cap.release()
    step = every if every > 0 else max(1, round(count / VIDEO_FRAMES_EXAMINED)) if count else 1

    def frames(wanted: Collection[str] | None) -> Iterator[tuple[str, Image]]:
        cap = cv2.VideoCapture(str(path))
        try:
            index, left = 0, None if wanted is None else set(wanted)
            while cap.grab():
                name = f"{path.name}#{index:06d}"
                take = index % step == 0 if left is None else name in left
                index += 1
                if not take:
                    continue
                ok, img = cap.retrieve()
                if ok:
                    yield name, img
                if left is not None:
                    left.discard(name)
                    if not left:
                        return
        finally:
            cap.release()

    return frames


def live_source(device: str, seconds: float, capture_fps: float, limit: int = 300) -> FrameSource:
    """Frames grabbed from a camera (an index such as ``0``, or a device or stream path)
    for ``seconds`` at most ``capture_fps``, kept in memory: a live camera cannot be
    read twice, and calibration looks at the chosen frames again."""
    cap = cv2.VideoCapture(int(device) if device.isdigit() else device)
    if not cap.isOpened():
        raise CalibrationError(f"camera {device}: cannot be opened")
    kept: list[tuple[str, Image]] = []
    t0 = last = time.monotonic()
    index = 0
    try:
        while time.monotonic() - t0 < seconds and len(kept) < limit:
            ok, img = cap.read()
            if not ok:
                break  # end of a stream, or the camera went away: use what was captured
            now = time.monotonic()
            if kept and now - last < 1.0 / capture_fps:
                continue
            last = now
            kept.append((f"live#{index:06d}", cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)))
            index += 1
            print(f"\rcaptured {len(kept)} frames", end="", file=sys.stderr, flush=True)
    finally:
        cap.release()
    print(file=sys.stderr)
    if not kept:
        raise CalibrationError(f"camera {device}: delivered no frame")

    def frames(wanted: Collection[str] | None) -> Iterator[tuple[str, Image]]:
        for name, img in kept:
            if wanted is None or name in wanted:
                yield name, img

    return frames


def open_source(sources: list[str], every: int = 0) -> FrameSource:
    """A folder, a video, image files (as a shell expands ``left*.jpg``) or one quoted
    glob pattern."""
    if len(sources) == 1 and any(ch in sources[0] for ch in "*?["):
        pattern = Path(sources[0])
        files = sorted(pattern.parent.glob(pattern.name))
        return image_files_source(files, sources[0])
    paths = [Path(s) for s in sources]
    for p in paths:
        if not p.exists():
            raise CalibrationError(f"{p}: no such folder or file")
    if len(paths) == 1 and paths[0].is_dir():
        return image_folder_source(paths[0])
    if len(paths) == 1 and paths[0].suffix.lower() not in IMAGE_SUFFIXES:
        return video_source(paths[0], every)
    for p in paths:
        if p.is_dir() or p.suffix.lower() not in IMAGE_SUFFIXES:
            raise CalibrationError(f"{p}: give one folder, one video, or image files")
    return image_files_source(paths, sources[0])


# ---------------------------------------------------------------- commands


def _board_spec(args: argparse.Namespace) -> BoardSpec:
    return BoardSpec(
        kind=args.board,
        cols=args.cols,
        rows=args.rows,
        square_m=args.square_mm * 1e-3,
        marker_m=None if args.marker_mm is None else args.marker_mm * 1e-3,
        dictionary=args.dict,
        legacy=args.legacy,
    )


def _flags(args: argparse.Namespace) -> int:
    flags = cv2.CALIB_FIX_ASPECT_RATIO if args.fix_aspect else 0
    if args.zero_tangent:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if args.fix_k3:
        flags |= cv2.CALIB_FIX_K3
    if args.fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    return flags


def _with_progress(frames: FrameSource, desc: str) -> FrameSource:
    """``frames`` drawing a bar (frames examined) while the board is searched for."""
    from navapp.progress import progress

    def source(wanted: Collection[str] | None) -> Iterator[tuple[str, Image]]:
        return progress(frames(wanted), None, desc)

    return source


def _cmd_intrinsics(args: argparse.Namespace) -> int:
    from navapp.report.document import prepare_out_dir

    spec = _board_spec(args)
    if args.out:
        check_output_path(args.out)
    if args.report:
        prepare_out_dir(args.report)
    if args.max_frames < 3:
        raise CalibrationError(f"--max-frames: {args.max_frames} is too few (at least 3)")
    if bool(args.camera) == bool(args.source):
        raise CalibrationError("give either image folder/video/files or --camera, not both")
    if args.camera:
        where = f"camera {args.camera}"
        frames = live_source(args.camera, args.seconds, args.capture_fps)
    else:
        where = args.source[0] if len(args.source) == 1 else str(Path(args.source[0]).parent)
        frames = open_source(args.source, args.every)
    result = calibrate_intrinsics(
        _with_progress(frames, "calibrate: find the board"),
        spec,
        flags=_flags(args),
        max_views=args.max_frames,
        source=where,
    )
    for line in result.summary_lines():
        print(line)
    if args.report:
        from navapp.report.document import write_report
        from navapp.report.pictures import intrinsics_report

        write_report(intrinsics_report(result, f"navapp calibrate intrinsics {where}"), args.report)
        print(f"wrote the report to {args.report}")
    if args.out:
        save_calibration(result, args.out)
        print(f"wrote {args.out}")
    if args.rig_camera:
        print(json.dumps(result.intrinsics.rig_camera_entry(args.rig_camera)))
    return 0


def _cmd_apply(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    check_writable(args.out or args.rig)
    if args.camera not in rig.camera_names:
        raise RigError(
            f"{args.rig}: no camera {args.camera!r} (cameras: {', '.join(rig.camera_names)})"
        )
    camera = rig.camera(args.camera)
    intr = load_intrinsics(args.calibration, expected_size=(camera.width, camera.height))
    new_cam = intr.for_camera(camera, args.calibration)
    cams = tuple(new_cam if c.name == camera.name else c for c in rig.cameras)
    out = args.out or args.rig
    save_rig(replace(rig, cameras=cams), out)
    print(f"wrote {out}: camera {camera.name!r} now fx {new_cam.fx:.2f} from {args.calibration}")
    return 0


COIL_KITS = {"single": CoilSpec(), "multi": MULTI_TAG_COIL}


def _cmd_print_tags(args: argparse.Namespace) -> int:
    how = "vector PDF" if Path(args.out).suffix.lower() == ".pdf" else f"{args.dpi:g} dpi"
    if args.device:
        if args.ids or args.size_mm or args.coil:
            raise PrintError("--device prints the rig's device tags: drop --ids/--size-mm/--coil")
        paths = print_device_kit(load_rig(args.device), args.out, dpi=args.dpi, page=args.page)
        print(
            f"wrote {', '.join(map(str, paths))}: the handheld's kit from {args.device} ({how}); "
            "print at 100 % and check the 100 mm bar"
        )
        return 0
    if args.coil:
        if args.ids or args.size_mm:
            raise PrintError("--coil prints the coil's own tags and sizes: drop --ids/--size-mm")
        paths = print_coil_kit(COIL_KITS[args.coil], args.out, dpi=args.dpi, page=args.page)
        print(
            f"wrote {', '.join(map(str, paths))}: the {args.coil}-tag coil's kit ({how}), each "
            "tag beside its mount; print at 100 % and check the 100 mm bar"
        )
        return 0
    if not args.ids or args.size_mm is None:
        raise PrintError(
            "print-tags: give --ids and --size-mm, or --coil single|multi, or --device rig.json"
        )
    ids = parse_ids(args.ids)
    paths = print_tags(
        ids, args.size_mm * 1e-3, args.out, dpi=args.dpi, page=args.page, labels=not args.no_labels
    )
    print(
        f"wrote {', '.join(map(str, paths))}: {len(ids)} tag36h11 tags, black square "
        f"{args.size_mm:g} mm ({how}); print at 100 % and check the 100 mm bar"
    )
    return 0


def _cmd_print_board(args: argparse.Namespace) -> int:
    spec = _board_spec(args)
    paths = print_board(spec, args.out, dpi=args.dpi, page=args.page)
    print(f"wrote {', '.join(map(str, paths))}: {spec.describe()}")
    print(f"calibrate with: navapp calibrate intrinsics SRC {spec.cli_args()}")
    return 0


def _open_recording(args: argparse.Namespace) -> tuple[Recording, Rig]:
    """The recording and the rig to calibrate: ``--rig`` if given, else the recording's."""
    if args.out:
        check_writable(args.out)
    rec = Recording.open(args.recording)
    return rec, load_rig(args.rig) if args.rig else rec.rig


def _image_bar(rec: Recording, rig: Rig, max_frames: int, desc: str):
    """A bar over the images ``collect_detections`` will read (frames x cameras)."""
    from navapp.progress import Bar

    return Bar(len(spread_frames(rec.frames, max_frames)) * len(rig.cameras), desc, "image")


def _with_record(rig: Rig, key: str, record: dict) -> Rig:
    calib = dict(rig.extra.get("calibration") or {})
    calib[key] = record
    return replace(rig, extra={**rig.extra, "calibration": calib})


def _cmd_extrinsics(args: argparse.Namespace) -> int:
    rec, rig = _open_recording(args)
    with _image_bar(rec, rig, args.max_frames, "calibrate: detect") as bar:
        res = estimate_extrinsics(rec, rig, max_frames=args.max_frames, on_image=bar.update)
    for line in res.summary_lines():
        print(line)
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    save_rig(_with_record(res.rig, "extrinsics", calibration_record(res, str(rec.path))), args.out)
    print(f"wrote {args.out}: camera poses (world = {res.world_camera})")
    return 0


def _cmd_layout(args: argparse.Namespace) -> int:
    rec, rig = _open_recording(args)
    with _image_bar(rec, rig, args.max_frames, "calibrate: detect") as bar:
        res = estimate_layout(
            rec,
            args.body,
            rig,
            args.reference_tag,
            max_frames=args.max_frames,
            on_image=bar.update,
        )
    for line in res.summary_lines():
        print(line)
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    out = _with_record(
        res.rig,
        f"layout.{args.body}",
        {
            "source": str(rec.path),
            "reference_tag": res.reference_tag,
            "rms_px": round(res.rms_px, 4),
            "tag_residual_px": {str(k): round(v, 4) for k, v in res.tag_residual_px.items()},
        },
    )
    if res.cameras_solved:
        record = {
            "source": str(rec.path),
            "rms_px": round(res.rms_px, 4),
            "residual_px": {k: round(v, 4) for k, v in res.residual_px.items()},
            "frames": len(res.frames_used),
        }
        out = _with_record(out, "extrinsics", record)
    save_rig(out, args.out)
    also = " and camera poses" if res.cameras_solved else ""
    print(f"wrote {args.out}: layout of {args.body!r}{also}")
    return 0


def _tracked_poses(path: str, rig: Rig, body: str) -> list:
    """``T_world_body`` of every frame of a recording in which the body is tracked."""
    from navapp.offline import iter_track, offline_pipeline
    from navapp.progress import progress

    rec = Recording.open(path)
    states = progress(iter_track(rec, offline_pipeline(rig)), len(rec.frames), "calibrate: track")
    poses = [st.result.T_world(body) for st in states]
    return [T for T in poses if T is not None]


def _used(used: int, tracked: int) -> str:
    return f"{tracked} poses" if used == tracked else f"{used} of {tracked} poses"


def _cmd_coil_centre(args: argparse.Namespace) -> int:
    check_writable(args.out)
    rig = load_rig(args.rig)
    if args.body not in rig.bodies:
        raise RigError(f"{args.rig}: no body {args.body!r} (bodies: {', '.join(rig.bodies)})")
    if not rig.has_extrinsics:
        raise RigError(f"{args.rig}: no camera poses (run `navapp calibrate extrinsics` first)")
    poses = _tracked_poses(args.recording, rig, args.body)
    handle = _tracked_poses(args.handle, rig, args.body) if args.handle else None
    res = coil_centre_from_pivot(rig, poses, args.body, handle)
    c = 1000.0 * res.centre_old
    print(
        f"{args.body}: centre at [{c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}] mm in the old frame "
        f"({_used(res.poses_used, len(poses))}, pivot residual {res.rms_mm:.2f} mm); origin "
        f"moved {res.shift_mm:.1f} mm, axes turned {res.rotation_deg:.2f} deg"
    )
    if handle is not None:
        print(
            f"{args.body}: handle pivot {_used(res.handle_poses_used, len(handle))}, "
            f"residual {res.handle_rms_mm:.2f} mm"
        )
    save_rig(res.rig, args.out)
    print(f"wrote {args.out}")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    rec, rig = _open_recording(args)
    with _image_bar(rec, rig, args.max_frames, "calibrate: detect") as bar:
        dets = collect_detections(rec, rig, max_frames=args.max_frames, on_image=bar.update)
    check = check_extrinsics(rig, dets)
    for c in check.cameras:
        print(c.line())
    moved = check.moved
    if not moved:
        print("no camera has moved since calibration")
        return 0
    print(f"cameras moved since calibration: {', '.join(moved)}")
    if args.out:
        updated = _with_record(
            check.updated_rig, "extrinsics", calibration_record(check.estimate, args.recording)
        )
        save_rig(updated, args.out)
        print(f"wrote {args.out}: {', '.join(moved)} re-estimated, the other cameras kept")
    else:
        print("recalibrate: add --out rig.json to re-estimate the moved cameras only")
    return 1


# ---------------------------------------------------------------- parsers


class _MetresToMm(argparse.Action):
    """The old metres spelling of a size option (``--square-m``): still read, as mm, with
    a one-line notice, so scripts keep working while every size on the CLI is in mm."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        new = "--" + self.dest.replace("_", "-")
        print(
            f"navapp: {option_string} (metres) is deprecated; use {new} "
            f"{values * 1e3:g} (millimetres)",
            file=sys.stderr,
        )
        setattr(namespace, self.dest, values * 1e3)


def _add_size_mm(p: argparse.ArgumentParser, name: str, help: str, required: bool = False) -> None:
    """``--NAME-mm``, and the deprecated ``--NAME-m`` (metres) read into the same field."""
    group = p.add_mutually_exclusive_group(required=required)
    group.add_argument(f"--{name}-mm", type=float, metavar="MM", help=help)
    group.add_argument(
        f"--{name}-m",
        dest=f"{name}_mm",
        type=float,
        action=_MetresToMm,
        metavar="METRES",
        help=f"deprecated: the {name} edge in metres",
    )


def _add_board_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--board", choices=BOARD_KINDS, required=True, help="chessboard or ChArUco")
    p.add_argument(
        "--cols",
        type=int,
        required=True,
        help="chessboard: inner corners across; charuco: squares across",
    )
    p.add_argument(
        "--rows",
        type=int,
        required=True,
        help="chessboard: inner corners down; charuco: squares down",
    )
    _add_size_mm(p, "square", "square edge, mm", required=True)
    _add_size_mm(p, "marker", "charuco: marker edge, mm")
    p.add_argument("--dict", default="DICT_6X6_250", help="charuco: ArUco dictionary")
    p.add_argument(
        "--legacy",
        action="store_true",
        help="charuco: board printed by OpenCV < 4.6 (differs for even --rows)",
    )


def add_calibrate_parser(subparsers: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """``navapp calibrate ...``; returns its sub-command set so more steps can join it."""
    c = subparsers.add_parser("calibrate", help="camera calibration")
    csub = c.add_subparsers(dest="calibrate", required=True)

    i = csub.add_parser(
        "intrinsics",
        help="intrinsics from an image folder or a video of a chessboard or ChArUco board",
    )
    i.add_argument(
        "source", nargs="*", help="image folder, video file, or image files (e.g. DIR/left*.jpg)"
    )
    _add_board_args(i)
    i.add_argument(
        "--camera", help="capture live from this camera (index such as 0, or a device path)"
    )
    i.add_argument("--seconds", type=float, default=30.0, help="live capture length (s)")
    i.add_argument(
        "--capture-fps",
        type=float,
        default=4.0,
        help="live frames kept per second (move the "
        "board between them: tilt it, cover the corners)",
    )
    i.add_argument("--out", help="write the result: .yml/.yaml (OpenCV FileStorage YAML) or .json")
    i.add_argument(
        "--max-frames",
        type=int,
        default=DEFAULT_MAX_VIEWS,
        help="views to calibrate from, chosen for coverage and tilt (default %(default)s)",
    )
    i.add_argument(
        "--every",
        type=int,
        default=0,
        help=f"video: examine every N-th frame (default: about "
        f"{VIDEO_FRAMES_EXAMINED} frames in all)",
    )
    i.add_argument(
        "--fix-aspect",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="fx = fy, OpenCV flags=2 (CALIB_FIX_ASPECT_RATIO) as in OpenCV's "
        "published sample run; --no-fix-aspect for flags=0",
    )
    i.add_argument("--zero-tangent", action="store_true", help="CALIB_ZERO_TANGENT_DIST")
    i.add_argument("--fix-k3", action="store_true", help="CALIB_FIX_K3")
    i.add_argument("--fix-principal-point", action="store_true", help="CALIB_FIX_PRINCIPAL_POINT")
    i.add_argument("--rig-camera", metavar="NAME", help="also print a rig.json camera entry")
    i.add_argument(
        "--report",
        metavar="DIR",
        help="also write report.html, report.json and PNGs: the board corners over the "
        "image (coverage) and the residual of each view",
    )
    i.set_defaults(func=_cmd_intrinsics)

    a = csub.add_parser("apply", help="put a calibration file's K and dist into a rig.json camera")
    a.add_argument("calibration", help="calibration file (.yml, .yaml, .json, .xml)")
    a.add_argument("--rig", required=True, help="rig.json to update")
    a.add_argument("--camera", required=True, help="camera name in the rig")
    a.add_argument("--out", help="write the updated rig here (default: overwrite --rig)")
    a.set_defaults(func=_cmd_apply)

    def recording_parser(name: str, help: str) -> argparse.ArgumentParser:
        p = csub.add_parser(name, help=help)
        p.add_argument("recording", help="recording folder (rig.json, frames.csv, camera folders)")
        p.add_argument("--rig", help="rig.json to start from (default: the recording's)")
        p.add_argument(
            "--max-frames",
            type=int,
            default=200,
            help="frames spread over the recording to use (default %(default)s)",
        )
        return p

    e = recording_parser("extrinsics", "camera poses from the tags seen by several cameras")
    e.add_argument("--out", required=True, help="rig.json to write (with the residual)")
    e.set_defaults(func=_cmd_extrinsics)

    lay = recording_parser(
        "layout", "learn where a body's tags sit (and the camera poses, if the rig has none)"
    )
    lay.add_argument("--body", required=True, help="body whose tags to place, e.g. head")
    lay.add_argument(
        "--reference-tag",
        type=int,
        help="tag that keeps its T_body_tag and so fixes the body frame (default: the first)",
    )
    lay.add_argument("--out", required=True, help="rig.json to write")
    lay.set_defaults(func=_cmd_layout)

    cc = csub.add_parser(
        "coil-centre",
        help="move the coil frame's origin to the coil centre, from a recording of the coil "
        "rocked with its centre resting in a divot",
    )
    cc.add_argument("recording", help="recording of the pivoting coil")
    cc.add_argument("--rig", required=True, help="rig.json with camera poses and the coil's tags")
    cc.add_argument("--body", default="coil", help="the rig body that was pivoted")
    cc.add_argument(
        "--handle", help="recording pivoting on a mark along the handle: sets +x towards it"
    )
    cc.add_argument("--out", required=True, help="rig.json to write")
    cc.set_defaults(func=_cmd_coil_centre)

    ch = recording_parser("check", "has a camera moved since calibration? (exit 1 if so)")
    ch.add_argument(
        "--out", help="write the rig with the moved cameras re-estimated (the others kept)"
    )
    ch.set_defaults(func=_cmd_check)
    return csub


def add_print_parser(subparsers: argparse._SubParsersAction) -> None:
    """``navapp print-tags`` and ``navapp print-board``."""
    pages = (*PAGE_SIZES_MM, "fit")
    t = subparsers.add_parser("print-tags", help="a PDF/PNG sheet of tag36h11 tags at true size")
    t.add_argument("--ids", help="ids and ranges, e.g. 0-4,10")
    t.add_argument("--size-mm", type=float, help="edge of the black square (8 of the 10 cells), mm")
    t.add_argument(
        "--coil",
        choices=tuple(COIL_KITS),
        help="instead of --ids/--size-mm: the coil's kit, each tag at its size beside where it "
        "goes (multi: the post tag and one on each wing)",
    )
    t.add_argument(
        "--device",
        metavar="RIG",
        help="instead of --ids/--size-mm: the handheld's tags of this rig.json (its 'device' "
        "or 'device:<name>' bodies), each at its size with where it goes",
    )
    t.add_argument("--out", required=True, help=".pdf (vector) or .png")
    t.add_argument("--dpi", type=float, default=DEFAULT_DPI, help="PNG resolution")
    t.add_argument("--page", choices=tuple(PAGE_SIZES_MM), default="a4", help="paper size")
    t.add_argument("--no-labels", action="store_true", help="no id under each tag")
    t.set_defaults(func=_cmd_print_tags)

    b = subparsers.add_parser("print-board", help="a calibration board PDF/PNG at true size")
    _add_board_args(b)
    b.add_argument("--out", required=True, help=".pdf (vector) or .png")
    b.add_argument("--dpi", type=float, default=DEFAULT_DPI, help="PNG resolution")
    b.add_argument(
        "--page", choices=pages, default="a4", help="paper size; fit = just the board (print shops)"
    )
    b.set_defaults(func=_cmd_print_board)
