"""PNG figures in the style of the paper's Figs 6–10, from `TimeSeries` only."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from rollservo_core.timeseries import TimeSeries  # noqa: E402


def save_png(fig, path: Path) -> Path:
    """Lay out `fig`, write it to `path` as PNG, close it; returns `path`."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _label(ts: TimeSeries) -> str:
    return str(ts.meta.get("controller", "?"))


def plot_comparison(
    series: Sequence[TimeSeries], out_dir: str | Path, *, prefix: str | None = None
) -> list[Path]:
    """Tracking, error, control and disturbance-estimate figures; returns the PNG paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    prefix = prefix or str(series[0].meta.get("scenario", "run"))
    paths = []

    def save(fig, name: str) -> None:
        paths.append(save_png(fig, out_dir / f"{prefix}_{name}.png"))

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(series[0].t, series[0]["x_d"] * 1e3, "k--", lw=1.2, label="x_d")
    for ts in series:
        ax.plot(ts.t, ts["x"] * 1e3, lw=1.0, label=_label(ts))
    ax.set(xlabel="t [s]", ylabel="position [mm]", title=f"{prefix}: position tracking")
    ax.legend()
    ax.grid(alpha=0.3)
    save(fig, "tracking")

    fig, ax = plt.subplots(figsize=(8, 4))
    for ts in series:
        ax.plot(ts.t, (ts["x"] - ts["x_d"]) * 1e6, lw=1.0, label=_label(ts))
    ax.set(xlabel="t [s]", ylabel="e = x - x_d [um]", title=f"{prefix}: tracking error")
    ax.legend()
    ax.grid(alpha=0.3)
    save(fig, "error")

    fig, ax = plt.subplots(figsize=(8, 4))
    for ts in series:
        ax.plot(ts.t, ts["u"], lw=0.8, label=_label(ts))
    ax.set(xlabel="t [s]", ylabel="valve command u [1]", title=f"{prefix}: control signal")
    ax.legend()
    ax.grid(alpha=0.3)
    save(fig, "control")

    with_eso = [ts for ts in series if "z4" in ts]
    if with_eso:
        fig, axes = plt.subplots(len(with_eso), 1, figsize=(8, 3 * len(with_eso)), squeeze=False)
        for ax, ts in zip(axes[:, 0], with_eso):
            ax.plot(ts.t, ts["f"], lw=0.8, color="0.6", label="true f (x''' - b0 u)")
            ax.plot(ts.t, ts["z4"], lw=1.0, label="ESO z4")
            ax.set(xlabel="t [s]", ylabel="[m/s^3]", title=f"{_label(ts)}: total disturbance")
            ax.legend()
            ax.grid(alpha=0.3)
        save(fig, "disturbance")
    return paths
