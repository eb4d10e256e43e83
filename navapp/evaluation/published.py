"""The paper's published figures, in one place, beside which every navapp figure is shown.

Source: Hu et al., "A Multi-Camera Optical Tag Neuronavigation and AR Augmentation
Framework for Non-Invasive Brain Stimulation" (three webcams, 24 mm AprilTags,
inverse-variance fusion of the per-camera poses). The paper numbers its cameras 1-3;
they are navapp's ``cam0``-``cam2`` in that order.
"""

from __future__ import annotations

SOURCE = (
    'Hu et al., "A Multi-Camera Optical Tag Neuronavigation and AR Augmentation Framework '
    'for Non-Invasive Brain Stimulation"'
)
RIG = "3 webcams, 24 mm AprilTags, inverse-variance fusion"

# 1. 2D reprojection error (eq. 6: mean norm of the corner residuals), 100 samples per
#    camera over 300-750 mm; no trend with distance.
REPROJECTION_PX = {"cam0": 0.063, "cam1": 0.064, "cam2": 0.069}
REPROJECTION_RANGE_MM = (300.0, 750.0)
REPROJECTION_SAMPLES = 100

# 2. Precision and accuracy: the coil still at 5 positions, 100 measurements each.
PRECISION_POSITIONS = 5
PRECISION_MEASUREMENTS = 100
DISTANCE_SD_MM = (0.07, 0.09)
ROTATION_SD_DEG = (0.04, 0.06)
DISTANCE_ABS_ERROR_MAX_MM = 0.5
ROTATION_ABS_ERROR_MAX_DEG = 0.3

# 3. Stimulation-point error over 15 targets (rows A1-A9, B1-B3, C1-C3).
STIMULATION_TARGETS = 15
STIMULATION_MEAN_MM = 4.94
STIMULATION_BINS_MM = (4.0, 6.0)  # < 4 mm, 4-6 mm, > 6 mm

# 4. Acquisition time over 50 consecutive frames.
ACQUISITION_FRAMES = 50
ACQUISITION_MEAN_S = 0.59
ACQUISITION_SD_S = 0.09
ACQUISITION_RANGE_S = (0.34, 0.88)
ACQUISITION_LIMIT_S = 0.8  # the share of acquisitions faster than this is reported


def as_json() -> dict:
    """Every published figure, as report.json carries it (``published``)."""
    return {
        "source": SOURCE,
        "rig": RIG,
        "reprojection": {
            "mean_px": REPROJECTION_PX,
            "range_mm": list(REPROJECTION_RANGE_MM),
            "samples_per_camera": REPROJECTION_SAMPLES,
            "trend_with_distance": "none",
        },
        "precision": {
            "positions": PRECISION_POSITIONS,
            "measurements": PRECISION_MEASUREMENTS,
            "distance_sd_mm": list(DISTANCE_SD_MM),
            "rotation_sd_deg": list(ROTATION_SD_DEG),
            "distance_abs_error_max_mm": DISTANCE_ABS_ERROR_MAX_MM,
            "rotation_abs_error_max_deg": ROTATION_ABS_ERROR_MAX_DEG,
        },
        "stimulation": {
            "targets": STIMULATION_TARGETS,
            "mean_error_mm": STIMULATION_MEAN_MM,
            "bins_mm": list(STIMULATION_BINS_MM),
        },
        "acquisition": {
            "frames": ACQUISITION_FRAMES,
            "mean_s": ACQUISITION_MEAN_S,
            "sd_s": ACQUISITION_SD_S,
            "min_s": ACQUISITION_RANGE_S[0],
            "max_s": ACQUISITION_RANGE_S[1],
            "limit_s": ACQUISITION_LIMIT_S,
        },
    }
