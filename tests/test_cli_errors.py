"""Bad input at the command line: one ``error:`` line, exit 2, before anything starts."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rollservo_msgs_util.bag.metadata import (
    METADATA_FILE,
    BagMetadata,
    FileMetadata,
    write_metadata_yaml,
)

ROOT = Path(__file__).resolve().parents[1]


def _run(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *argv], capture_output=True, text=True, timeout=120, cwd=cwd
    )


@pytest.mark.parametrize(
    "args, says",
    [
        (["--duration", "-1"], "--duration -1.0: must be a number of seconds in (0, 86400]"),
        (["--duration", "0"], "--duration 0.0: must be"),
        (["--duration", "nan"], "--duration nan: must be"),
        (["--duration", "1e9"], "--duration 1000000000.0: must be"),
        (["--domain-id", "300"], "--domain-id 300: must be 0..232"),
        (["--max-loop-faults", "2"], "--max-loop-faults 2.0: must be a fraction in [0, 1]"),
    ],
)
def test_bad_rig_arguments_exit_2_with_one_error_line_and_start_nothing(tmp_path, args, says):
    out = _run(str(ROOT / "run_rig.py"), *args, "--log-dir", str(tmp_path / "logs"), cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert out.stderr.splitlines() == [f"error: {says}"] or (
        len(out.stderr.splitlines()) == 1 and out.stderr.startswith(f"error: {says}")
    ), out.stderr
    assert not (tmp_path / "logs").exists()  # no node was started
    assert not (tmp_path / "bags").exists()


def test_a_scenario_duration_beyond_a_day_names_the_key_and_the_file(tmp_path):
    scenario = tmp_path / "long.yaml"
    scenario.write_text(
        "/**:\n  ros__parameters:\n    scenario:\n      duration_s: 1.0e9\n"
        "      reference: {kind: constant}\n"
    )
    out = _run(str(ROOT / "run_rig.py"), "--offline", "--scenario", str(scenario), cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert "scenario.duration_s" in out.stderr and "long.yaml" in out.stderr, out.stderr


def test_a_bag_whose_metadata_is_not_utf8_is_one_error_line(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / METADATA_FILE).write_bytes(b"rosbag2_bagfile_information:\n  version: \xff\xfe\n")
    for command in ("info", "report"):
        out = _run("-m", "rollservo_msgs_util", command, str(bag), cwd=tmp_path)
        assert out.returncode == 2, out.stderr  # the CLI's "bad bag" code
        assert out.stderr.splitlines() == [
            f"error: {bag / METADATA_FILE} is not UTF-8 text (byte 40: b'\\xff')"
        ], out.stderr


def test_a_full_disk_leaves_no_half_written_metadata(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root to mount a small tmpfs")
    if (
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(disk)]).returncode
        != 0
    ):
        pytest.skip("cannot mount a tmpfs here")
    try:
        fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while os.write(fd, b"\0" * 4096):
                pass
        except OSError:  # full
            pass
        finally:
            os.close(fd)
        with pytest.raises(OSError):
            write_metadata_yaml(
                disk,
                BagMetadata((FileMetadata("bag_0.mcap"),), custom_data={"padding": "x" * 20000}),
            )
        assert sorted(p.name for p in disk.iterdir()) == ["filler"]
    finally:
        subprocess.run(["umount", str(disk)], check=False)
