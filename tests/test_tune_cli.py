"""``rollservo-tune`` (`rollservo_sim.tune_cli`) end to end on a copy of the shipped params
file, with a search of a few evaluations: what it prints, writes and reports."""

from __future__ import annotations

import json
import shutil
import tempfile

import pytest

from rollservo_core.config import CONFIG_DIR
from rollservo_sim.tune_cli import main

SLOW = "bandwidth_rad_s: 30.0"
"""pid_ff's bandwidth in the copy: far below the tuned one, so the search improves it."""


@pytest.fixture
def config(tmp_path):
    path = tmp_path / "controllers.yaml"
    head, pid_ff = (
        (CONFIG_DIR / "controllers.yaml").read_text(encoding="utf-8").split("pid_ff:", 1)
    )
    configured = pid_ff.split("\n", 2)[1].strip()
    assert configured.startswith("bandwidth_rad_s:")
    path.write_text(head + "pid_ff:" + pid_ff.replace(configured, SLOW, 1), encoding="utf-8")
    return path


def _tune(config, *extra):
    return main(
        [
            "--controller",
            "pid_ff",
            "--max-evals",
            "4",
            "--n-init",
            "2",
            "--config",
            str(config),
            *extra,
        ]
    )


def test_an_unknown_controller_is_refused(capsys, config):
    assert main(["--controller", "bogus", "--config", str(config)]) == 2
    assert "no tuning parameters for controller 'bogus'" in capsys.readouterr().err


def test_an_invalid_params_file_is_an_error_not_a_traceback(capsys, tmp_path, config):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        config.read_text(encoding="utf-8").replace(SLOW, "bandwidth_rad_s: -1.0"), encoding="utf-8"
    )
    assert _tune(bad) == 2
    assert capsys.readouterr().err.startswith("error: controllers.pid_ff.bandwidth_rad_s")


def test_a_missing_params_file_is_an_error_naming_it(capsys, tmp_path):
    missing = tmp_path / "nowhere.yaml"
    assert _tune(missing) == 2
    assert capsys.readouterr().err == f"error: --config {missing}: no such file\n"


def test_a_dry_run_writes_nothing_and_evaluates_what_it_would_write(capsys, tmp_path, config):
    kept = tmp_path / "kept.yaml"
    shutil.copyfile(config, kept)
    report = tmp_path / "report.json"
    assert _tune(config, "--dry-run", "--report-json", str(report)) == 0
    assert config.read_bytes() == kept.read_bytes()
    out = capsys.readouterr().out
    assert "-> improved" in out and "wrote" not in out
    assert "evaluation scenarios, before -> after" in out
    (entry,) = json.loads(report.read_text(encoding="utf-8"))
    assert entry["controller"] == "pid_ff" and entry["improved"] and not entry["written"]
    assert len(entry["history"]) == 4
    assert entry["configured"] == {"pid_ff.bandwidth_rad_s": 30.0}
    assert entry["tuned_cost"] < entry["configured_cost"]
    assert sorted(entry["evaluation"]) == sorted(
        ["no_load_sine", "no_load_step", "load_noise", "roll_eccentricity", "strip_entry"]
    )
    before_after = entry["evaluation"]["no_load_sine"]
    assert (
        before_after["after"]["max_abs_error_after_settle_m"]
        < before_after["before"]["max_abs_error_after_settle_m"]
    )


def test_an_improvement_is_written_into_the_params_file(capsys, config):
    assert _tune(config, "--no-evaluate") == 0
    out = capsys.readouterr().out
    assert f"wrote {config.resolve()}" in out and "evaluation scenarios" not in out
    assert SLOW not in config.read_text(encoding="utf-8")


def test_a_run_and_a_failed_run_leave_nothing_in_the_temp_directory(monkeypatch, tmp_path, config):
    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        config.read_text(encoding="utf-8").replace(SLOW, "bandwidth_rad_s: -1.0"), encoding="utf-8"
    )
    assert _tune(bad) == 2
    assert _tune(config, "--dry-run") == 0
    assert not list(temp.iterdir())
