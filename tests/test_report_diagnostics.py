"""The plant's fail-safe changes as read back from its /diagnostics statuses."""

from __future__ import annotations

from rollservo_msgs_util.bag.report import fail_safe_onsets


def _status(on: bool, age_ms: str = "nan") -> dict[str, str]:
    return {"fail_safe": "true" if on else "false", "fail_safe_detect_age_ms": age_ms}


def test_an_onset_is_a_status_that_switches_the_fail_safe_on_with_its_command_age():
    statuses = [
        (1, _status(False)),
        (2, _status(True, "20.5")),
        (3, _status(True, "20.5")),
        (4, _status(False)),
        (5, _status(False)),
        (6, _status(True, "31.0")),
    ]
    assert fail_safe_onsets(statuses) == [(2, 20.5), (6, 31.0)]


def test_a_bag_whose_first_plant_status_is_fail_safe_starts_with_an_onset():
    assert fail_safe_onsets([(7, _status(True, "inf")), (8, _status(True, "inf"))]) == [
        (7, float("inf"))
    ]
