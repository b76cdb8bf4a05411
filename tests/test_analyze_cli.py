"""``rollservo-analyze``: margins, plots, the offline frequency-response check."""

import json
import math
from pathlib import Path

import pytest

from rollservo_sim.analyze_cli import main
from rollservo_sim.linear import linearise, margins
from rollservo_sim.scenario import load_scenario


def test_margins_json_holds_the_margins_of_the_loop(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert (
        main(
            ["margins", "--scenario", "no_load_step", "--controller", "pid_ff", "--json", str(out)]
        )
        == 0
    )
    (row,) = json.loads(out.read_text())
    expected = margins(linearise(load_scenario("no_load_step"), "pid_ff"))
    assert row["scenario"] == "no_load_step" and row["controller"] == "pid_ff"
    assert row["gain_margin_db"] == pytest.approx(expected.gain_margin_db)
    assert row["delay_margin_periods"] == pytest.approx(expected.delay_margin_periods)
    assert row["stable"] is True and row["notes"] == []
    table = capsys.readouterr().out
    assert "GM dB" in table and f"{expected.gain_margin_db:.1f}" in table


def test_margins_say_why_a_loop_has_none(capsys):
    args = ["margins", "--scenario", "no_load_step", "--controller", "ntsmc_adrc_paper"]
    assert main(args + ["--markdown"]) == 0
    table = capsys.readouterr().out
    assert table.startswith("| scenario | controller |")
    assert "ntsmc_adrc_paper [1] | - |" in table
    assert "[1] no_load_step / ntsmc_adrc_paper: controller 'ntsmc_adrc_paper' is not" in table


def test_plot_writes_bode_and_nyquist(tmp_path):
    args = ["plot", "--scenario", "no_load_step", "--controller", "ladrc", "--out", str(tmp_path)]
    assert main(args) == 0
    for name in ("no_load_step_bode.png", "no_load_step_nyquist.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_freqresp_offline_prints_the_agreement_and_writes_json_and_plot(tmp_path, capsys):
    js, png = tmp_path / "fr.json", tmp_path / "fr.png"
    args = ["freqresp", "--controller", "ladrc", "--json", str(js), "--plot", str(png)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "identification / ladrc: 16 segments" in text and "force_to_position" in text
    doc = json.loads(js.read_text())
    assert all(a["max_gain_error_db"] < 1.0 for a in doc["agreement"])
    assert len(doc["paths"]["force_to_position"]["frequency_hz"]) == 28
    assert png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    "args, message",
    [
        (["margins", "--controller", "nope"], "unknown controller 'nope'; choose one of"),
        (["margins", "--scenario", "no_such"], "no_such"),
        (["freqresp", "--scenario", "no_load_step", "--controller", "pid_ff"], "excites nothing"),
    ],
)
def test_a_bad_argument_exits_2_naming_it(args, message, capsys):
    assert main(args) == 2
    assert message in capsys.readouterr().err


def test_a_plant_file_with_twice_the_flow_gain_takes_6_db_off_the_gain_margin(tmp_path):
    """The loop is cut at the valve: a valve k times stronger makes the loop gain k L (the
    controller is built on the same file's plant, so only pid_ff, which has no model of
    it, keeps its own gains)."""
    plant = tmp_path / "plant.yaml"
    text = (Path(__file__).resolve().parents[1] / "config" / "plant.yaml").read_text()
    plant.write_text(text.replace("discharge_coefficient: 0.61", "discharge_coefficient: 1.22"))
    rows = {}
    for name, extra in (("nominal", []), ("strong", ["--plant-file", str(plant)])):
        out = tmp_path / f"{name}.json"
        args = ["margins", "--scenario", "no_load_step", "--controller", "pid_ff"]
        assert main(args + extra + ["--json", str(out)]) == 0
        (rows[name],) = json.loads(out.read_text())
    drop = rows["nominal"]["gain_margin_db"] - rows["strong"]["gain_margin_db"]
    assert drop == pytest.approx(20.0 * math.log10(2.0), abs=1e-3)
