"""`navapp bench paper` and `navapp qa`: the paper's report, on simulated rigs or a recording.

Both write ``report.html``, ``report.json`` and the PNGs into ``--out`` (made if missing,
checked writable before minutes of work) and print what a terminal reader wants first:
the paper-versus-navapp table, or the verdict per camera.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from navapp.cli_options import DETECTOR_KW

OUT_HELP = "folder for report.html, report.json and the PNGs (made if missing)"


def _command_line(default: str) -> str:
    return "navapp " + " ".join(sys.argv[1:]) if sys.argv[1:] else default


def _cmd_bench_paper(args: argparse.Namespace) -> int:
    from navapp.paperbench.run import readme_table, run_paper_bench
    from navapp.report.document import prepare_out_dir

    prepare_out_dir(args.out)
    report = run_paper_bench(
        args.out,
        quick=args.quick,
        seed=args.seed,
        workdir=args.workdir,
        command=_command_line("navapp bench paper"),
    )
    print(readme_table(report))
    print(f"wrote {Path(args.out) / 'report.html'}, report.json and the plots")
    return 0


def _cmd_qa(args: argparse.Namespace) -> int:
    from navapp.navigation import load_registration
    from navapp.qa import run_qa
    from navapp.report.document import prepare_out_dir

    prepare_out_dir(args.out)
    T_head_mri = load_registration(args.registration) if args.registration else None
    report = run_qa(
        args.rec,
        args.out,
        fusion=args.fusion,
        detector=args.detector,
        T_head_mri=T_head_mri,
        command=_command_line("navapp qa"),
    )
    for v in report.verdicts:
        print(f"{v['camera']}: {v['verdict']}: {v['why']}")
    print(f"wrote {Path(args.out) / 'report.html'}, report.json and the plots")
    return 0


# Each command's options as (flags, argparse keywords): read as a table, like the --help.
BENCH_PAPER_OPTIONS = (
    (("--out",), {"required": True, "help": OUT_HELP}),
    (("--quick",), {"action": "store_true",
                    "help": "fewer distances, measurements and frames per target: minutes, "
                            "not an hour"}),
    (("--seed",), {"type": int, "default": 0, "help": "seed of the simulated scenes"}),
    (("--workdir",), {"help": "keep the rendered recordings here and reuse them next time "
                              "(default: a temporary folder, removed at the end)"}),
)  # fmt: skip
QA_OPTIONS = (
    (("rec",), {"help": "recording folder (rig.json, frames.csv, <camera>/NNNNNN.jpg)"}),
    (("--out",), {"required": True, "help": OUT_HELP}),
    (("--fusion",), {"choices": ("joint", "paper"), "default": "joint",
                     "help": "as navapp track"}),
    (("--detector",), DETECTOR_KW),
    (("--registration",), {"help": 'JSON file {"T_head_mri": 4x4} for the timed stimulation '
                                   "point (default: identity, the template)"}),
)  # fmt: skip


def _add(parser: argparse.ArgumentParser, options: tuple, func) -> None:
    for flags, kw in options:
        parser.add_argument(*flags, **kw)
    parser.set_defaults(func=func)


def add_bench_paper_parser(bench: argparse._SubParsersAction) -> None:
    """``navapp bench paper``: one call in ``cli.build_parser``, under ``bench``."""
    help_ = "the paper's four experiments on simulated rigs: report.html, .json, PNGs"
    _add(bench.add_parser("paper", help=help_), BENCH_PAPER_OPTIONS, _cmd_bench_paper)


def add_qa_parser(sub: argparse._SubParsersAction) -> None:
    """``navapp qa``: one call in ``cli.build_parser``."""
    help_ = "quality check of a recording without truth: report.html, .json, PNGs, verdicts"
    _add(sub.add_parser("qa", help=help_), QA_OPTIONS, _cmd_qa)
