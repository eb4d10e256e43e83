"""The ``--report DIR`` of ``navapp calibrate intrinsics`` and ``navapp register``.

A calibration or a registration printed as numbers hides where it is weak: corners
only in the middle of the image leave the distortion at the edges guessed, and scalp
points that sit off the fitted scalp show where the template does not fit this head.
Each report is the same three files as ``navapp qa``'s (``report.html``, ``report.json``,
PNGs).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from navapp.anatomy.digitize import DigitizationResult
from navapp.calibration.intrinsics import COVERAGE_GRID, CalibrationResult
from navapp.report import plots
from navapp.report.document import Plot, Report, Section, Table, machine


def intrinsics_report(result: CalibrationResult, command: str = "") -> Report:
    """The coverage of the image by the board corners, and each view's residual."""
    c = result.intrinsics
    views = result.views
    names = [Path(v.source).name for v in views]
    with_corners = [v for v in views if v.corners_px is not None]
    coverage = Section(
        "coverage",
        "Board corners over the image",
        summary=(
            f"{sum(v.n_points for v in views)} corners of {len(views)} views over the "
            f"{c.width}x{c.height} image; {100 * result.coverage:.0f} % of an "
            f"{COVERAGE_GRID[0]}x{COVERAGE_GRID[1]} grid holds a corner. Empty cells, "
            "above all at the edges and corners, leave the lens distortion there guessed: "
            "show the board there."
        ),
        data={
            "coverage": result.coverage,
            "grid": list(COVERAGE_GRID),
            "image_size": [c.width, c.height],
        },
    )
    if with_corners:
        coverage.plots.append(
            Plot(
                "coverage",
                "board corners of every view over the image, coloured by the view's RMS",
                plots.coverage_map(
                    [v.corners_px for v in with_corners],
                    [v.rms_px for v in with_corners],
                    (c.width, c.height),
                    title="calibration coverage",
                    grid=COVERAGE_GRID,
                ),
            )
        )
    residuals = Section(
        "views",
        "Residual per view",
        summary=(
            f"RMS reprojection error {c.rms_px:.3f} px over all views. A view far above the "
            "others is blurred or misdetected (listed as an outlier)."
        ),
        data={
            "rms_px": c.rms_px,
            "views": [
                {
                    "source": v.source,
                    "rms_px": v.rms_px,
                    "points": v.n_points,
                    "tilt_deg": v.tilt_deg,
                }
                for v in views
            ],
            "outliers": list(result.outliers),
            "warnings": list(result.warnings),
        },
        tables=[
            Table(
                "views",
                ["view", "RMS (px)", "corners", "tilt (deg)"],
                [[n, v.rms_px, v.n_points, v.tilt_deg] for n, v in zip(names, views, strict=True)],
            )
        ],
        plots=[
            Plot(
                "view_residuals",
                "RMS reprojection error per view; dashed: the RMS over all views",
                plots.grouped_bars(
                    names,
                    {"RMS per view": [v.rms_px for v in views]},
                    title="residual per view",
                    ylabel="RMS reprojection error (px)",
                    xlabel="view",
                    lines=[(c.rms_px, f"all views: {c.rms_px:.3f}")],
                ),
            )
        ],
        notes=[f"outlier: {o}" for o in result.outliers]
        + [f"warning: {w}" for w in result.warnings],
    )
    return Report(
        title="navapp calibrate intrinsics",
        kind="navapp-calibration-report/1",
        sections=[coverage, residuals],
        intro=" ".join(result.summary_lines()[:4]),
        meta={"command": command or "navapp calibrate intrinsics", "machine": machine()},
    )


def registration_report(result: DigitizationResult, command: str = "") -> Report:
    """The digitized scalp points coloured by their distance to the registered scalp, and
    the error of each fiducial."""
    icp = result.icp
    scalp = Section(
        "scalp",
        "Scalp points against the registered scalp",
        summary=(
            f"{len(result.scalp_points_head)} digitized scalp points (head frame), coloured by "
            "their distance to the registered template scalp"
            + (
                ""
                if icp is None
                else f"; ICP RMS {icp.rms_mm:.2f} mm over the inliers, {icp.n_outliers} outliers "
                "(points off the skin: the tip lifted, hair) left out of the fit"
            )
            + ". A region of large distances is where the template does not fit this head."
        ),
        data={
            "points": len(result.scalp_points_head),
            "icp_rms_mm": None if icp is None else icp.rms_mm,
            "outliers": None if icp is None else icp.n_outliers,
            "distances_mm": None if icp is None else _distance_summary(icp.distances_mm),
            "scale": [float(s) for s in result.scale],
        },
    )
    if icp is not None and len(result.scalp_points_head):
        scalp.plots.append(
            Plot(
                "scalp_points",
                "digitized scalp points coloured by their distance to the registered scalp",
                plots.scalp_distances(
                    result.scalp_points_head,
                    icp.distances_mm,
                    title="scalp points: distance to the registered scalp",
                    inliers=icp.inliers,
                ),
            )
        )
    else:
        scalp.notes.append("no scalp points: registration from the fiducials alone")
    names = list(result.fiducial_error_mm)
    fre = result.fre_mm
    fiducials = Section(
        "fiducials",
        "Fiducial errors",
        summary=(
            "Per fiducial: the error of the fiducial registration alone (FRE), and the "
            "distance from the template's landmark, moved by the final registration, to the "
            "digitized point."
        ),
        data={
            "fre_mm": fre,
            "fiducial_error_mm": result.fiducial_error_mm,
            "pivot_rms_mm": None if result.pivot is None else result.pivot.rms_mm,
        },
        tables=[
            Table(
                "fiducials",
                ["fiducial", "FRE (mm)", "after ICP (mm)", "still frames"],
                [
                    [
                        k,
                        fre.get(k),
                        result.fiducial_error_mm[k],
                        result.fiducials[k].frames_used if k in result.fiducials else None,
                    ]
                    for k in names
                ],
            )
        ],
        plots=[
            Plot(
                "fiducial_errors",
                "per-fiducial error: fiducial registration alone and after ICP",
                plots.grouped_bars(
                    names,
                    {
                        "FRE (fiducials alone)": [fre.get(k) for k in names],
                        "after ICP": [result.fiducial_error_mm[k] for k in names],
                    },
                    title="fiducial errors",
                    ylabel="error (mm)",
                    xlabel="fiducial",
                ),
            )
        ],
        notes=[f"warning: {w}" for w in result.warnings],
    )
    return Report(
        title="navapp register",
        kind="navapp-registration-report/1",
        sections=[scalp, fiducials],
        intro=" ".join(result.summary_lines()),
        meta={
            "command": command or "navapp register",
            "anatomy": result.anatomy,
            "scaling": result.scaling,
            "machine": machine(),
        },
    )


def _distance_summary(values: np.ndarray) -> dict:
    v = np.asarray(values, float)
    return (
        {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}
        if v.size
        else {}
    )
