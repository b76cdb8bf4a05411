"""The suite's own rules (tests/conftest.py): a test that starts ROS processes is marked
``ros``, so ``-m "not ros"`` starts none."""

from __future__ import annotations

import pytest

from conftest import DOMAIN_IDS, reserve_domain


def test_a_test_not_marked_ros_cannot_take_a_domain():
    with pytest.raises(RuntimeError, match="is not marked ros"):
        with reserve_domain():
            pass


@pytest.mark.ros
def test_a_test_marked_ros_takes_a_domain():
    with reserve_domain() as domain:
        assert domain in DOMAIN_IDS
