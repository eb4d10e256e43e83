"""The report's plots, drawn with matplotlib's object API on the Agg canvas.

No ``pyplot``: it keeps global figure state and picks a GUI backend when a display is
around; ``Figure`` + ``savefig`` render off-screen and free the figure with it, so a
long benchmark or a headless server never opens a window or leaks figures. Every plot
has a title, axis labels with units and, where the paper gives one, its figure as a
reference line.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.ticker import FuncFormatter, LogLocator

PAPER_STYLE = {"color": "#c0392b", "linestyle": "--", "linewidth": 1.3}
COLOURS = ("#2e86c1", "#e67e22", "#27ae60", "#8e44ad", "#7f8c8d")


def png(fig: Figure, dpi: int = 110) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def _log_axis(ax) -> None:
    """A log y axis labelled in plain numbers (0.05, not 5x10^-2): the decades, and 2 and 5
    between them in smaller type (every minor tick labelled would overlap)."""
    ax.set_yscale("log")
    plain = FuncFormatter(lambda v, _pos: f"{v:g}")
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_locator(LogLocator(base=10.0, subs=(2.0, 5.0)))
    ax.yaxis.set_minor_formatter(plain)
    ax.tick_params(axis="y", which="minor", labelsize=7)


def box_by_distance(
    per_camera: Mapping[str, Mapping[str, Sequence[Sequence[float]]]],
    bin_edges_mm: Sequence[float],
    *,
    title: str,
    ylabel: str,
    reference: Mapping[str, float] | None = None,
    reference_label: str = "paper",
    log: bool = True,
) -> bytes:
    """Box plots per camera (one panel each) and distance bin, one box per estimator.

    ``per_camera[camera][estimator][bin]`` holds the values of that bin. A log axis by
    default: residuals of a few hundredths of a pixel sit beside ones of a pixel.
    """
    cams = list(per_camera)
    fig = Figure(layout="constrained", figsize=(4.2 * max(len(cams), 1), 4.0))
    axes = fig.subplots(1, max(len(cams), 1), sharey=True, squeeze=False)[0]
    edges = np.asarray(bin_edges_mm, float)
    centres = 0.5 * (edges[:-1] + edges[1:])
    width = 0.8 * float(np.min(np.diff(edges))) if len(edges) > 1 else 40.0
    for ax, cam in zip(axes, cams, strict=False):
        estimators = list(per_camera[cam])
        w = width / max(len(estimators), 1)
        for k, est in enumerate(estimators):
            bins = per_camera[cam][est]
            pos = [
                c + (k - (len(estimators) - 1) / 2) * w
                for c, b in zip(centres, bins, strict=True)
                if b
            ]
            data = [b for b in bins if b]
            if not data:
                continue
            colour = COLOURS[k % len(COLOURS)]
            bp = ax.boxplot(
                data,
                positions=pos,
                widths=0.85 * w,
                patch_artist=True,
                showfliers=True,
                flierprops={"markersize": 2, "alpha": 0.5},
                medianprops={"color": "black"},
                manage_ticks=False,
            )
            for patch in bp["boxes"]:
                patch.set_facecolor(colour)
                patch.set_alpha(0.75)
            ax.plot([], [], color=colour, linewidth=6, alpha=0.75, label=est)
        if reference and cam in reference:
            ax.axhline(
                reference[cam], label=f"{reference_label}: {reference[cam]:g}", **PAPER_STYLE
            )
        ax.set_title(cam)
        if log:
            _log_axis(ax)
        ax.set_xlabel("camera-to-tag distance (mm)")
        ax.set_xlim(edges[0] - 10, edges[-1] + 10)
        ax.set_xticks(edges)
        ax.tick_params(axis="x", labelrotation=45)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[0].set_ylabel(ylabel)
    fig.suptitle(title)
    return png(fig)


def grouped_bars(
    groups: Sequence[str],
    series: Mapping[str, Sequence[float | None]],
    *,
    title: str,
    ylabel: str,
    xlabel: str = "",
    band: tuple[float, float] | None = None,
    band_label: str = "paper",
    lines: Sequence[tuple[float, str]] = (),
    log: bool = False,
    ax=None,
    fig: Figure | None = None,
) -> bytes | None:
    """Bars per group, one per series; ``band``: the paper's range shaded, ``lines``:
    horizontal reference lines (value, label). Draws into ``ax`` when given."""
    own = ax is None
    if own:
        width = max(6.0, 0.55 * len(groups) * max(len(series), 1) + 2)
        fig = Figure(layout="constrained", figsize=(width, 4.0))
        ax = fig.subplots()
    x = np.arange(len(groups))
    n = max(len(series), 1)
    w = 0.8 / n
    for k, (label, values) in enumerate(series.items()):
        v = np.array([np.nan if y is None else y for y in values], float)
        ax.bar(x + (k - (n - 1) / 2) * w, v, w, label=label, color=COLOURS[k % len(COLOURS)])
    if band is not None:
        ax.axhspan(
            band[0],
            band[1],
            color="#c0392b",
            alpha=0.15,
            label=f"{band_label}: {band[0]:g}-{band[1]:g}",
        )
    for value, label in lines:
        ax.axhline(value, label=label, **PAPER_STYLE)
    if log:
        _log_axis(ax)
    ax.set_xticks(x)
    ax.set_xticklabels(
        groups, rotation=45 if len(groups) > 6 else 0, ha="right" if len(groups) > 6 else "center"
    )
    ax.set_ylabel(ylabel)
    if xlabel:
        ax.set_xlabel(xlabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    return png(fig) if own else None


def precision_panels(
    positions: Sequence[str],
    panels: Sequence[
        tuple[
            str, str, Mapping[str, Sequence[float | None]], tuple[float, float] | None, float | None
        ]
    ],
    title: str,
) -> bytes:
    """A row of ``grouped_bars`` panels: (title, ylabel, series, paper band, paper max)."""
    fig = Figure(layout="constrained", figsize=(5.0 * len(panels), 4.2))
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (ptitle, ylabel, series, band, limit) in zip(axes, panels, strict=True):
        lines = [] if limit is None else [(limit, f"paper: under {limit:g}")]
        grouped_bars(
            positions,
            series,
            title=ptitle,
            ylabel=ylabel,
            xlabel="coil position",
            band=band,
            lines=lines,
            log=True,
            ax=ax,
            fig=fig,
        )
    fig.suptitle(title)
    return png(fig)


def target_errors(
    targets: Sequence[str],
    panels: Sequence[tuple[str, Mapping[str, Sequence[float | None]]]],
    *,
    bins_mm: Sequence[float],
    paper_mean_mm: float,
    title: str,
) -> bytes:
    """Per-target errors, one panel per ``(panel title, {run: errors})``, one bar per run;
    the bin edges and the paper's mean as lines. Untracked targets show no bar."""
    width = max(7.0, 0.45 * len(targets) * max(len(p[1]) for p in panels) + 2)
    fig = Figure(layout="constrained", figsize=(width, 3.6 * len(panels) + 0.4))
    axes = fig.subplots(len(panels), 1, squeeze=False)[:, 0]
    for k, (ax, (ptitle, errors_mm)) in enumerate(zip(axes, panels, strict=True)):
        xlabel = "target" if k == len(panels) - 1 else ""
        grouped_bars(
            targets, errors_mm, title=ptitle, ylabel="error (mm)", xlabel=xlabel, ax=ax, fig=fig
        )
        for value, style in zip(bins_mm, (":", "-."), strict=False):
            ax.axhline(
                value, color="#555555", linestyle=style, linewidth=1.1, label=f"{value:g} mm"
            )
        ax.axhline(paper_mean_mm, label=f"paper mean: {paper_mean_mm:g} mm", **PAPER_STYLE)
        vals = [v for s in errors_mm.values() for v in s if v is not None]
        ax.set_ylim(0, 1.15 * max([paper_mean_mm, *bins_mm, *vals]))
        ax.legend(fontsize=7, ncol=3)
    fig.suptitle(title)
    return png(fig)


def timing(
    times_ms: Mapping[str, Sequence[float]],
    stages_ms: Mapping[str, Mapping[str, float]],
    *,
    paper_mean_s: float,
    paper_range_s: tuple[float, float],
    limit_s: float,
    title: str,
) -> bytes:
    """Left: histogram of the time per frame set (log axis: navapp's milliseconds beside
    the paper's tenths of a second). Right: mean milliseconds per stage, stacked."""
    fig = Figure(layout="constrained", figsize=(11.0, 4.2))
    ax, bx = fig.subplots(1, 2, gridspec_kw={"width_ratios": [3, 2]})
    all_t = [t for ts in times_ms.values() for t in ts if t > 0]
    lo = min([*all_t, 1000 * paper_range_s[0]]) / 1.5
    hi = max([*all_t, 1000 * limit_s]) * 1.5
    edges = np.geomspace(lo, hi, 50)
    for k, (label, ts) in enumerate(times_ms.items()):
        ax.hist(
            [t for t in ts if t > 0],
            bins=edges,
            alpha=0.7,
            label=label,
            color=COLOURS[k % len(COLOURS)],
        )
    ax.axvspan(
        1000 * paper_range_s[0],
        1000 * paper_range_s[1],
        color="#c0392b",
        alpha=0.12,
        label=f"paper range {paper_range_s[0]:g}-{paper_range_s[1]:g} s",
    )
    ax.axvline(1000 * paper_mean_s, label=f"paper mean {paper_mean_s:g} s", **PAPER_STYLE)
    ax.axvline(1000 * limit_s, color="#555555", linestyle=":", label=f"{limit_s:g} s")
    ax.set_xscale("log")
    ax.set_xlabel("time per frame set (ms, log scale)")
    ax.set_ylabel("frame sets")
    ax.set_title("acquisition time")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    labels = list(stages_ms)
    bottom = np.zeros(len(labels))
    stage_names = list(next(iter(stages_ms.values()))) if stages_ms else []
    for k, st in enumerate(stage_names):
        v = np.array([stages_ms[lab][st] for lab in labels])
        bx.bar(labels, v, bottom=bottom, label=st, color=COLOURS[k % len(COLOURS)])
        bottom += v
    bx.set_ylabel("mean time per frame set (ms, one thread, on CPU)")
    bx.set_title("per stage")
    bx.legend(fontsize=7)
    bx.grid(axis="y", alpha=0.3)
    fig.suptitle(title)
    return png(fig)


def coverage_map(
    corners_px: Sequence[np.ndarray],
    view_rms_px: Sequence[float],
    image_size: tuple[int, int],
    *,
    title: str,
    grid: tuple[int, int] | None = None,
) -> bytes:
    """Every board corner over the image, coloured by its view's RMS residual (px)."""
    w, h = image_size
    fig = Figure(layout="constrained", figsize=(8.0, 8.0 * h / w + 0.9))
    ax = fig.subplots()
    pts = [np.asarray(c, float).reshape(-1, 2) for c in corners_px]
    colour = np.concatenate([np.full(len(p), r) for p, r in zip(pts, view_rms_px, strict=True)])
    xy = np.concatenate(pts) if pts else np.zeros((0, 2))
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=colour, s=4, cmap="viridis")
    cb = fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.04)
    cb.set_label("view RMS residual (px)")
    if grid is not None:
        cw, ch = w / grid[0], h / grid[1]
        hit = np.zeros((grid[1], grid[0]), bool)
        i = np.clip((xy[:, 1] / ch).astype(int), 0, grid[1] - 1)
        j = np.clip((xy[:, 0] / cw).astype(int), 0, grid[0] - 1)
        hit[i, j] = True
        for r, c in zip(*np.nonzero(~hit), strict=True):
            ax.add_patch(
                Rectangle(
                    (c * cw, r * ch),
                    cw,
                    ch,
                    color="#c0392b",
                    alpha=0.12,
                    linewidth=0,
                    label="no corner" if not ax.patches else None,
                )
            )
        for k in range(1, grid[0]):
            ax.axvline(k * cw, color="#bbbbbb", linewidth=0.5)
        for k in range(1, grid[1]):
            ax.axhline(k * ch, color="#bbbbbb", linewidth=0.5)
        if not hit.all():
            ax.legend(loc="upper right", fontsize=7)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("image x (px)")
    ax.set_ylabel("image y (px)")
    ax.set_title(title)
    return png(fig)


def scalp_distances(
    points_head: np.ndarray,
    distance_mm: np.ndarray,
    *,
    title: str,
    inliers: np.ndarray | None = None,
) -> bytes:
    """Digitized scalp points seen from above and from the left, coloured by their
    distance to the registered scalp (mm); points the fit left out (``~inliers``) ringed."""
    p = 1000.0 * np.asarray(points_head, float).reshape(-1, 3)
    d = np.asarray(distance_mm, float)
    out = np.zeros(len(p), bool) if inliers is None else ~np.asarray(inliers, bool)
    fig = Figure(layout="constrained", figsize=(11.0, 4.8))
    axes = fig.subplots(1, 2)
    vmax = max(float(np.percentile(d, 98)) if d.size else 1.0, 0.5)
    views = (
        ("from above", 0, 1, "x: right (mm)", "y: nose (mm)"),
        ("from the left", 1, 2, "y: nose (mm)", "z: up (mm)"),
    )
    for ax, (name, i, j, xl, yl) in zip(axes, views, strict=True):
        sc = ax.scatter(p[:, i], p[:, j], c=d, s=14, cmap="plasma", vmin=0, vmax=vmax)
        if out.any():
            ax.scatter(
                p[out, i],
                p[out, j],
                s=60,
                facecolors="none",
                edgecolors="black",
                linewidths=0.8,
                label="left out of the fit",
            )
            ax.legend(loc="upper right", fontsize=7)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
    cb = fig.colorbar(sc, ax=axes, fraction=0.03, pad=0.02)
    cb.set_label("distance to the registered scalp (mm)")
    fig.suptitle(title)
    return png(fig)
