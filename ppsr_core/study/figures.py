"""Study figures (matplotlib, Agg backend, PNG): the tip-to-focus error CDF per synchronizer,
and the error against the breathing variability."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

#: File names of the study figures.
STUDY_FIGURES: tuple[str, ...] = ("error_cdf", "error_vs_variability")


def _subplots(**kwargs: Any) -> tuple[Any, Any]:
    """One axes on a bare ``Figure`` (Agg when saved; no pyplot, so thread-safe)."""
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    return fig, fig.subplots()


def study_figures(rows: list[dict[str, Any]], spec: Any, out_dir: str | Path) -> list[Path]:
    """Write ``error_cdf.png`` and ``error_vs_variability.png`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, ax = _subplots(figsize=(6.4, 4.2), dpi=100)
    for sync in spec.synchronizers:
        sub = [r for r in rows if r["synchronizer"] == sync]
        ttf = np.sort(
            [
                r["tip_to_focus_mm"]
                for r in sub
                if r["outcome"] == "done" and r["tip_to_focus_mm"] is not None
            ]
        )
        if not sub:
            continue
        # over every puncture: one that made no insertion never reaches any radius
        frac = np.arange(1, ttf.size + 1) / len(sub)
        ax.step(
            np.concatenate(([0.0], ttf)),
            np.concatenate(([0.0], frac)),
            where="post",
            label=f"{sync} ({ttf.size}/{len(sub)} inserted)",
        )
    for r in (1.0, 2.0, 5.0):
        ax.axvline(r, color="0.8", lw=0.8, zorder=0)
    ax.set_xlabel("tip to focus at the end of insertion [mm]")
    ax.set_ylabel("fraction of punctures")
    ax.set_ylim(0.0, 1.02)
    ax.set_title(f"{spec.name}: {spec.patients} patients x {spec.punctures} punctures")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out / "error_cdf.png")
    fig.savefig(paths[-1])

    x_name = "period_cv" if spec.breathing == "irregular" else "period_s"
    x_label = {
        "period_cv": "breath-length variability (coefficient of variation)",
        "period_s": "breathing period T [s]",
    }[x_name]
    fig, ax = _subplots(figsize=(6.4, 4.2), dpi=100)
    for sync, marker in zip(spec.synchronizers, "os^", strict=False):
        pts = [
            (r[x_name], r["tip_to_focus_mm"])
            for r in rows
            if r["synchronizer"] == sync
            and r["outcome"] == "done"
            and r["tip_to_focus_mm"] is not None
            and r[x_name] is not None
        ]
        if pts:
            xs, ys = zip(*pts, strict=True)
            ax.scatter(xs, ys, marker=marker, s=18, alpha=0.7, label=sync)
    ax.set_xlabel(x_label)
    ax.set_ylabel("tip to focus [mm]")
    ax.set_title("error against breathing variability")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    fig.tight_layout()
    paths.append(out / "error_vs_variability.png")
    fig.savefig(paths[-1])
    return paths
