"""Frequency responses and plant identification from real-time rig bags, and an identified
plant file in the rig's modes."""

import json
import subprocess
from pathlib import Path

import pytest

from rollservo_msgs_util.bag.cli import main as bag_main
from rollservo_sim.scenario import load_scenario
from conftest import reserve_domain
from ros_helpers import run_rig

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]


def _run_rig(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    with reserve_domain() as domain:
        proc = run_rig(tmp, domain, *args)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc


@pytest.fixture(scope="module")
def real_time_run(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    """8 s of `identification` with ladrc at 1 kHz wall clock (6 segments after the
    settle time): the finished ``run_rig.py`` and its bag. Whether the run was
    trustworthy depends on the host: the realtime tests judge it (`rig_bag`), so a run the
    host disturbed fails them and is re-run, not a setup error that never is."""
    tmp = tmp_path_factory.mktemp("identification_rig")
    args = ("--scenario", "identification", "--controller", "ladrc", "--duration", "8")
    with reserve_domain() as domain:
        proc = run_rig(tmp, domain, *args, "--bag-dir", str(tmp / "bags"))
    (bag,) = (tmp / "bags").iterdir()
    return proc, bag


@pytest.fixture
def rig_bag(real_time_run) -> Path:
    """The bag of `real_time_run`, once the run is seen to be trustworthy (exit 0)."""
    proc, bag = real_time_run
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return bag


@pytest.mark.realtime
def test_a_real_time_rig_bag_gives_the_predicted_response_within_1_db_and_5_deg(
    rig_bag, tmp_path, capsys
):
    """x / x_d, u / x_d and x / F_L at every line with coherence >= 0.9 (18 s runs here:
    every line, within 0.16 dB and 1.5 deg for ntsmc_adrc, ladrc and pid_ff)."""
    out = tmp_path / "fr.json"
    assert bag_main(["freqresp", str(rig_bag), "--json", str(out)]) == 0
    print(capsys.readouterr().out)
    doc = json.loads(out.read_text())
    assert doc["controller"] == "ladrc" and doc["segments"] == 6
    for a in doc["agreement"]:
        assert a["lines"] >= 20, a
        assert a["max_gain_error_db"] <= 1.0 and a["max_phase_error_deg"] <= 5.0, a


@pytest.mark.realtime
def test_a_real_time_rig_bag_identifies_the_plant_it_ran(rig_bag, tmp_path, capsys):
    out = tmp_path / "id.json"
    assert bag_main(["identify", str(rig_bag), "--json", str(out)]) == 0
    print(capsys.readouterr().out)
    nominal = load_scenario("identification").plant
    for p in json.loads(out.read_text())["parameters"]:
        if p["name"] == "leakage_m5_per_n_s":
            assert not p["identifiable"]
        else:
            assert p["identifiable"], p
            assert p["value"] == pytest.approx(getattr(nominal, p["name"]), rel=0.05), p


def test_a_lockstep_bag_of_a_plant_off_the_nominal_identifies_that_plant(tmp_path, capsys):
    """The rig runs a plant file with m x 1.3, beta_e x 0.7, C_d x 0.8 and C_t x 10 (its
    controller knows them too: identification does not care); ``rollservo-bag identify``
    starts from the nominal plant and finds the true one."""
    true = {
        "mass_kg": 1950.0,
        "bulk_modulus_pa": 4.9e8,
        "discharge_coefficient": 0.488,
        "leakage_m5_per_n_s": 5.0e-15,
    }
    text = (ROOT / "config" / "plant.yaml").read_text()
    for old, new in (
        ("mass_kg: 1500.0", "mass_kg: 1950.0"),
        ("bulk_modulus_pa: 7.0e8", "bulk_modulus_pa: 4.9e8"),
        ("discharge_coefficient: 0.61", "discharge_coefficient: 0.488"),
        ("leakage_m5_per_n_s: 5.0e-16", "leakage_m5_per_n_s: 5.0e-15"),
    ):
        assert old in text
        text = text.replace(old, new)
    plant = tmp_path / "true_plant.yaml"
    plant.write_text(text)
    args = ("--scenario", "identification", "--controller", "ntsmc_adrc", "--duration", "8")
    _run_rig(tmp_path, "--lockstep", *args, "--plant-file", str(plant), "--bag-dir", str(tmp_path))
    (bag,) = tmp_path.glob("identification-*")
    out = tmp_path / "id.json"
    assert bag_main(["identify", str(bag), "--json", str(out)]) == 0
    print(capsys.readouterr().out)
    got = {p["name"]: p for p in json.loads(out.read_text())["parameters"]}
    for name in ("mass_kg", "bulk_modulus_pa", "discharge_coefficient"):
        assert got[name]["value"] == pytest.approx(true[name], rel=0.05), got[name]
    assert got["viscous_damping_n_s_per_m"]["value"] == pytest.approx(2.25e6, rel=0.05)
    assert not got["leakage_m5_per_n_s"]["identifiable"]


def test_lockstep_with_a_plant_file_gives_the_offline_metrics_with_it(tmp_path):
    """``--plant-file`` (what ``rollservo-bag identify --write-plant`` writes) reaches the
    nodes: the lockstep run equals the offline one with the same file, and differs from
    the run without it."""
    plant = tmp_path / "plant.yaml"
    plant.write_text(
        (ROOT / "config" / "plant.yaml")
        .read_text()
        .replace("mass_kg: 1500.0", "mass_kg: 1950.0")
        .replace("discharge_coefficient: 0.61", "discharge_coefficient: 0.488")
    )
    common = ("--scenario", "no_load_step", "--controller", "ladrc", "--duration", "1.5")
    runs = {}
    for name, extra in (
        ("lockstep", ("--lockstep", "--no-record", "--plant-file", str(plant))),
        ("offline", ("--offline", "--plant-file", str(plant))),
        ("nominal", ("--offline",)),
    ):
        out = tmp_path / f"{name}.json"
        _run_rig(tmp_path, *common, *extra, "--metrics-json", str(out))
        runs[name] = json.loads(out.read_text())
    keys = ("max_abs_error_m", "rms_error_m", "control_tv_per_s", "settle_time_s")
    assert [runs["lockstep"][k] for k in keys] == [runs["offline"][k] for k in keys]
    assert runs["offline"]["rms_error_m"] != runs["nominal"]["rms_error_m"]
