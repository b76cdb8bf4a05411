"""Figures of the linearised loop: Bode (L, S, T), Nyquist, and a measured frequency
response over its prediction."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rollservo_sim.freqresp import MeasuredResponse  # noqa: E402
from rollservo_sim.linear import LoopResponse  # noqa: E402
from rollservo_sim.plots import save_png  # noqa: E402

PATHS = {
    "reference_to_position": ("x / x_d", "dB"),
    "reference_to_command": ("u / x_d", "dB re 1/m"),
    "force_to_position": ("x / F_L", "dB re m/N"),
}


def _db(values: np.ndarray) -> np.ndarray:
    return 20.0 * np.log10(np.abs(values))


def _deg(values: np.ndarray) -> np.ndarray:
    return np.degrees(np.unwrap(np.angle(values)))


def plot_bode(responses: Mapping[str, LoopResponse], path: Path, *, title: str) -> Path:
    """``|L|`` and angle L at the valve, ``|S|`` and ``|T|``, one line per controller."""
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for name, r in responses.items():
        f = r.frequency_hz
        axes[0].semilogx(f, _db(r.loop_gain), label=name)
        axes[1].semilogx(f, _deg(r.loop_gain), label=name)
        line = axes[2].semilogx(f, _db(r.sensitivity), label=f"{name} |S|")
        axes[2].semilogx(f, _db(r.complementary_sensitivity), "--", color=line[0].get_color())
    axes[0].axhline(0.0, color="k", lw=0.6)
    axes[1].axhline(-180.0, color="k", lw=0.6)
    axes[0].set_ylabel("|L| (dB)")
    axes[1].set_ylabel("angle L (deg)")
    axes[2].set_ylabel("|S| solid, |T| dashed (dB)")
    axes[2].set_xlabel("frequency (Hz)")
    axes[0].set_title(title)
    axes[0].legend(fontsize=8)
    for ax in axes:
        ax.grid(True, which="both", lw=0.3)
    return save_png(fig, path)


def plot_nyquist(responses: Mapping[str, LoopResponse], path: Path, *, title: str) -> Path:
    """L(e^jwT) from the lowest frequency to the Nyquist frequency, the unit circle and
    the critical point -1 (axes clipped to ``|L|`` <= 3)."""
    fig, ax = plt.subplots(figsize=(6, 6))
    theta = np.linspace(0.0, 2.0 * np.pi, 361)
    ax.plot(np.cos(theta), np.sin(theta), color="0.7", lw=0.6)
    ax.plot([-1.0], [0.0], "k+", ms=12)
    for name, r in responses.items():
        ax.plot(r.loop_gain.real, r.loop_gain.imag, label=name)
    ax.set_xlim(-3.0, 3.0)
    ax.set_ylim(-3.0, 3.0)
    ax.set_aspect("equal")
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(True, lw=0.3)
    return save_png(fig, path)


def plot_measured(
    measured: MeasuredResponse,
    predicted: LoopResponse,
    path: Path,
    *,
    title: str,
    min_coherence: float,
) -> Path:
    """Each measured path (markers; hollow where the coherence is below `min_coherence`)
    over its prediction (line): gain, phase, and the coherence."""
    names = [n for n in PATHS if getattr(measured, n) is not None]
    fig, axes = plt.subplots(3, len(names), figsize=(4.5 * len(names), 9), squeeze=False)
    for col, name in enumerate(names):
        m = getattr(measured, name)
        p = getattr(predicted, name)
        label, unit = PATHS[name]
        good = m.coherence >= min_coherence
        gain, phase = axes[0, col], axes[1, col]
        gain.semilogx(predicted.frequency_hz, _db(p), color="C0", label="predicted")
        phase.semilogx(predicted.frequency_hz, np.degrees(np.angle(p)), color="C0")
        for mask, face in ((good, "C1"), (~good, "none")):
            gain.semilogx(m.frequency_hz[mask], _db(m.response[mask]), "o", mfc=face, mec="C1")
            phase.semilogx(
                m.frequency_hz[mask],
                np.degrees(np.angle(m.response[mask])),
                "o",
                mfc=face,
                mec="C1",
            )
        axes[2, col].semilogx(m.frequency_hz, m.coherence, "o", color="C1")
        axes[2, col].axhline(min_coherence, color="k", lw=0.6)
        gain.set_title(f"{label}")
        gain.set_ylabel(f"gain ({unit})")
        phase.set_ylabel("phase (deg)")
        axes[2, col].set_ylabel("coherence")
        axes[2, col].set_xlabel("frequency (Hz)")
        gain.legend(["predicted", "measured"], fontsize=8)
        for ax in axes[:, col]:
            ax.grid(True, which="both", lw=0.3)
    fig.suptitle(title)
    return save_png(fig, path)
