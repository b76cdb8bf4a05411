"""The frequency responses measured from a real-time rig's bag match the linearised loop."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rollservo_msgs_util.bag.cli import main as bag_main
from rollservo_msgs_util.ros.lifeline import COMMAND_TOKEN_ENV
from conftest import reserve_domain

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.realtime
def test_a_real_time_rig_bag_gives_the_predicted_response_within_1_db_and_5_deg(tmp_path, capsys):
    """8 s of `identification` at 1 kHz wall clock (6 segments after the settle time):
    x / x_d, u / x_d and x / F_L at every line with coherence >= 0.9 (18 s here: every
    line, within 0.16 dB and 1.5 deg for ntsmc_adrc, ladrc and pid_ff)."""
    with reserve_domain() as domain:
        proc = subprocess.run(
            [
                sys.executable,
                str(ROOT / "run_rig.py"),
                "--scenario",
                "identification",
                "--controller",
                "ladrc",
                "--duration",
                "8",
                "--domain-id",
                str(domain),
                "--bag-dir",
                str(tmp_path / "bags"),
                "--log-dir",
                str(tmp_path / "logs"),
            ],
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, COMMAND_TOKEN_ENV: "0123456789abcdef"},
        )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (bag,) = (tmp_path / "bags").iterdir()
    out = tmp_path / "fr.json"
    assert bag_main(["freqresp", str(bag), "--json", str(out)]) == 0
    print(capsys.readouterr().out)
    doc = json.loads(out.read_text())
    assert doc["controller"] == "ladrc" and doc["segments"] == 6
    for a in doc["agreement"]:
        assert a["lines"] >= 20, a
        assert a["max_gain_error_db"] <= 1.0 and a["max_phase_error_deg"] <= 5.0, a
