"""Which controller to pick against sensor noise and plant mismatch.

For each sensor noise level sigma (``scenario.sensor.noise_std_m``; quantisation and the
rest of the scenario unchanged) every controller runs on the nominal plant and, with
``draws`` > 0, on the robustness sweep's draws of the plant (`rollservo_sim.sweep`, the
same seeded box at every sigma). The controllers keep their configured gains; the
noise-aware ones (``ntsmc_adrc``, ``ntsmc``: Kalman observer) read sigma from the sensor
spec, as they do in every scenario.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from rollservo_controller.analysis import noise_response
from rollservo_controller.ntsmc_adrc import ModelAssistedNtsmcAdrc
from rollservo_sim.loop import ControllerLoop
from rollservo_sim.metrics import compute_metrics
from rollservo_sim.scenario import Scenario
from rollservo_sim.simulator import simulate
from rollservo_sim.sweep import run_sweep

STUDY_CONTROLLERS = ("ntsmc_adrc", "ntsmc", "pid_ff", "ladrc")
"""The four controllers of the comparison (``ntsmc_adrc_paper`` does not track here)."""
STUDY_SIGMAS_M = (0.1e-6, 0.2e-6, 0.5e-6, 1.0e-6, 2.0e-6, 5.0e-6)
"""Sensor noise standard deviations of the study, m."""


def with_sensor_noise(scenario: Scenario, sigma_m: float) -> Scenario:
    """`scenario` with the sensor's noise standard deviation set to `sigma_m` (m)."""
    sensor = dataclasses.replace(scenario.sensor, noise_std_m=float(sigma_m))
    return dataclasses.replace(scenario, sensor=sensor)


@dataclass
class NoiseStudy:
    """Results: one row per (sigma, controller); `rows` is JSON-ready."""

    scenario: str
    amplitude_m: float
    draws: int
    seed: int
    rows: list[dict[str, Any]] = field(default_factory=list)

    def row(self, sigma_m: float, controller: str) -> dict[str, Any]:
        """The row of (`sigma_m`, `controller`)."""
        for r in self.rows:
            if r["controller"] == controller and abs(r["sigma_m"] - sigma_m) <= 1e-15:
                return r
        raise KeyError((sigma_m, controller))

    @property
    def sigmas_m(self) -> list[float]:
        return sorted({r["sigma_m"] for r in self.rows})

    @property
    def controllers(self) -> list[str]:
        return list(dict.fromkeys(r["controller"] for r in self.rows))

    def to_json(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "amplitude_m": self.amplitude_m,
            "draws": self.draws,
            "seed": self.seed,
            "rows": self.rows,
        }


def run_noise_study(
    scenario: Scenario,
    controllers: Sequence[str] = STUDY_CONTROLLERS,
    sigmas_m: Sequence[float] = STUDY_SIGMAS_M,
    *,
    draws: int = 0,
    seed: int = 0,
    workers: int | None = None,
    progress: TextIO | None = None,
) -> NoiseStudy:
    """Run the study (see the module docstring); `draws` = 0 skips the mismatch part."""
    study = NoiseStudy(scenario.name, abs(float(scenario.reference.amplitude_m)), draws, seed)
    for sigma in sigmas_m:
        noisy = with_sensor_noise(scenario, sigma)
        sweep = (
            run_sweep(noisy, controllers, draws=draws, seed=seed, workers=workers).summary()[
                "controllers"
            ]
            if draws
            else {}
        )
        for name in controllers:
            m = compute_metrics(simulate(noisy, name)[0])
            row = {
                "sigma_m": float(sigma),
                "controller": name,
                "max_abs_error_after_settle_m": m["max_abs_error_after_settle_m"],
                "rms_error_after_settle_m": m["rms_error_after_settle_m"],
                "control_tv_per_s": m["control_tv_per_s"],
            }
            if draws:
                s = sweep[name]
                row.update(
                    {
                        k: s[k]
                        for k in (
                            "stable_fraction",
                            "max_abs_error_after_settle_m_p50",
                            "max_abs_error_after_settle_m_p95",
                            "max_abs_error_after_settle_m_max",
                            "control_tv_per_s_p50",
                        )
                    }
                )
            study.rows.append(row)
            if progress is not None:
                print(
                    f"sigma {sigma * 1e6:g} um  {name:10s}  max |e| "
                    f"{row['max_abs_error_after_settle_m'] * 1e6:.3g} um  TV "
                    f"{row['control_tv_per_s']:.3g} /s",
                    file=progress,
                    flush=True,
                )
    return study


def format_noise_table(study: NoiseStudy) -> str:
    """Markdown table: per sigma, each controller's max ``|e|`` after settle (um) / TV (1/s)
    on the nominal plant, and with draws the p95 / max of max ``|e|`` over the draws."""
    names = study.controllers
    head = "| sensor noise sigma [um] | " + " | ".join(f"`{n}`" for n in names) + " |"
    lines = [head, "|---|" + "---|" * len(names)]
    for sigma in study.sigmas_m:
        cells = []
        for n in names:
            r = study.row(sigma, n)
            cell = f"{r['max_abs_error_after_settle_m'] * 1e6:.3g} / {r['control_tv_per_s']:.3g}"
            if study.draws:
                cell += (
                    f" ({r['max_abs_error_after_settle_m_p95'] * 1e6:.3g} / "
                    f"{r['max_abs_error_after_settle_m_max'] * 1e6:.3g}"
                    + (
                        ""
                        if r["stable_fraction"] == 1.0
                        else f", {100 * r['stable_fraction']:.3g} % stable"
                    )
                    + ")"
                )
            cells.append(cell)
        lines.append(f"| {sigma * 1e6:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_noise_study(study: NoiseStudy, path: str | Path) -> Path:
    """Max ``|e|`` after settle and control TV against sigma (log-log), one line per
    controller (nominal plant solid, the draws' p95 dashed)."""
    import matplotlib.pyplot as plt

    from rollservo_sim.plots import save_png

    fig, (ax_e, ax_tv) = plt.subplots(1, 2, figsize=(10, 4))
    sig = [s * 1e6 for s in study.sigmas_m]
    for n in study.controllers:
        rows = [study.row(s, n) for s in study.sigmas_m]
        (line,) = ax_e.loglog(
            sig, [r["max_abs_error_after_settle_m"] * 1e6 for r in rows], "o-", label=n
        )
        if study.draws:
            ax_e.loglog(
                sig,
                [r["max_abs_error_after_settle_m_p95"] * 1e6 for r in rows],
                "--",
                color=line.get_color(),
                lw=1,
            )
        ax_tv.loglog(sig, [r["control_tv_per_s"] for r in rows], "o-", label=n)
    ax_e.set_xlabel("sensor noise sigma [um]")
    ax_e.set_ylabel("max |e| after settle [um]")
    ax_e.set_title(
        f"{study.scenario}: tracking error"
        + (f" (dashed: p95 of {study.draws} plant draws)" if study.draws else ""),
        fontsize=9,
    )
    ax_tv.set_xlabel("sensor noise sigma [um]")
    ax_tv.set_ylabel("control TV [1/s]")
    ax_tv.set_title("valve activity (nominal plant)", fontsize=9)
    for ax in (ax_e, ax_tv):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_png(fig, path)


def write_noise_study(study: NoiseStudy, path: str | Path) -> Path:
    """The study as JSON."""
    path = Path(path)
    path.write_text(json.dumps(study.to_json(), indent=1) + "\n", encoding="utf-8")
    return path


def noise_budget(
    scenario: Scenario,
    sigmas_m: Sequence[float] = STUDY_SIGMAS_M,
    reaching_gains_1_s: Sequence[float] = (30.0, 100.0, 300.0, 1000.0),
) -> list[dict[str, float]]:
    """What each reaching gain K of ``ntsmc_adrc`` can afford: the linear closed loop's
    response to the sensor noise (`rollservo_controller.analysis.noise_response`, nominal
    plant, valve gain b0) at each sigma, with the observer designed for that sigma as it
    is in a run. Rows: sigma_m, reaching_gain_1_s, control_tv_per_s, position_std_m."""
    rows = []
    for sigma in sigmas_m:
        noisy = with_sensor_noise(scenario, sigma)
        for gain in reaching_gains_1_s:
            cfg = noisy.controllers
            law = dataclasses.replace(cfg.discrete_ntsmc, reaching_gain_1_s=float(gain))
            tuned = dataclasses.replace(
                noisy, controllers=dataclasses.replace(cfg, discrete_ntsmc=law)
            )
            ctrl = ControllerLoop(tuned, "ntsmc_adrc").ctrl
            assert isinstance(ctrl, ModelAssistedNtsmcAdrc)  # what make_controller builds
            r = noise_response(ctrl, tuned.plant, delay_samples=tuned.loop_delay_samples)
            rows.append(
                {
                    "sigma_m": float(sigma),
                    "reaching_gain_1_s": float(gain),
                    "control_tv_per_s": sigma * r.control_tv_per_s,
                    "position_std_m": sigma * r.position_std,
                }
            )
    return rows


def format_noise_budget(rows: Sequence[Mapping[str, float]]) -> str:
    """Markdown table: per sigma, for each K the predicted control TV (1/s) / position
    jitter (um, standard deviation)."""
    gains = list(dict.fromkeys(r["reaching_gain_1_s"] for r in rows))
    sigmas = list(dict.fromkeys(r["sigma_m"] for r in rows))
    lines = [
        "| sensor noise sigma [um] | " + " | ".join(f"K = {k:g} /s" for k in gains) + " |",
        "|---|" + "---|" * len(gains),
    ]
    for sigma in sigmas:
        cells = [
            next(
                f"{r['control_tv_per_s']:.3g} / {r['position_std_m'] * 1e6:.3g}"
                for r in rows
                if r["sigma_m"] == sigma and r["reaching_gain_1_s"] == k
            )
            for k in gains
        ]
        lines.append(f"| {sigma * 1e6:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
