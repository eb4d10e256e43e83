"""Command-line options shared by several commands, defined once so that their choices,
defaults and help cannot drift apart."""

from __future__ import annotations

import argparse

DETECTOR_CHOICES = ("apriltag", "opencv")
DETECTOR_KW: dict = {
    "choices": DETECTOR_CHOICES,
    "default": "apriltag",
    "help": "AprilTag 3 (the accurate default) or OpenCV's aruco",
}


def add_detector_option(parser: argparse.ArgumentParser) -> None:
    """``--detector``: which tag detector finds the corners (track, register, qa)."""
    parser.add_argument("--detector", **DETECTOR_KW)
