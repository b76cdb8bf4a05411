"""The plant node's own ROS parameters (`PlantNodeParams`): declared and validated by
`SectionParameters`, as the controller's, so a bad value is refused naming the parameter
at start-up and on ``ros2 param set``; the ones fixed for the run are read-only.

The node runs in this process (no spin: parameters are set through the node's own
``set_parameters``, which runs the same callbacks as the SetParameters service)."""

from __future__ import annotations

import dataclasses

import pytest
import rclpy
from rclpy.parameter import Parameter

from rollservo_core.config import CONFIG_DIR, read_params_file
from rollservo_core.errors import ParameterError
from rollservo_core.params import build
from rollservo_msgs_util.nodes import plant as plant_module
from rollservo_msgs_util.nodes.plant import FIXED_PARAMETERS, PlantNodeParams
from rollservo_msgs_util.rig.rig import node_command

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

BEFORE = {
    "command_timeout_s": 0.020,
    "running": True,
    "start_min_position_subscribers": 1,
    "start_min_truth_subscribers": 0,
    "timing_dump": "",
    "run_duration_s": 0.0,
    "lockstep": False,
    "lockstep_answer_timeout_s": 10.0,
}
"""The defaults the node declared by hand before `PlantNodeParams`."""


def test_the_defaults_are_the_ones_declared_before():
    assert dataclasses.asdict(PlantNodeParams()) == BEFORE
    assert {type(v) for v in dataclasses.asdict(PlantNodeParams()).values()} == {
        float,
        bool,
        int,
        str,
    }


def test_no_packaged_params_file_sets_them():
    """Their one source of defaults is the dataclass (else tests/test_defaults.py must
    compare them with the packaged YAML)."""
    for path in sorted(CONFIG_DIR.rglob("*.yaml")):
        assert not set(read_params_file(path)) & set(BEFORE), path


@pytest.mark.parametrize(
    ("key", "value", "reason"),
    [
        ("command_timeout_s", -1.0, "must be > 0.0"),
        ("command_timeout_s", 0.0, "must be > 0.0"),
        ("command_timeout_s", 10.0, "must be < 10.0"),
        ("run_duration_s", -0.5, "must be >= 0.0"),
        ("run_duration_s", float("inf"), "must be finite"),
        ("lockstep_answer_timeout_s", 0.0, "must be > 0.0"),
        ("start_min_position_subscribers", -1, "must be >= 0"),
        ("start_min_truth_subscribers", 1.5, "expected an integer"),
        ("running", 1, "expected true or false"),
        ("timing_dump", 3, "expected a string"),
    ],
)
def test_a_bad_value_names_the_parameter_and_the_file(key, value, reason):
    with pytest.raises(ParameterError) as err:
        build(PlantNodeParams, {key: value}, source="x.yaml")
    assert str(err.value).startswith(f"{key} in x.yaml: {reason}")


@pytest.fixture
def start_plant(domain_id):
    nodes = []

    def start(**params):
        argv = node_command("rollservo_plant", "no_load_sine", params=params)
        rclpy.init(args=argv[argv.index("--ros-args") :], domain_id=domain_id)
        node = plant_module.PlantNode()
        nodes.append(node)
        return node

    try:
        yield start
    finally:
        for node in nodes:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


def test_a_bad_start_up_value_is_refused_naming_the_parameter(start_plant):
    with pytest.raises(
        ParameterError, match=r"^command_timeout_s in node rollservo_plant: must be > 0.0"
    ):
        start_plant(command_timeout_s=-1.0)


def test_set_parameters_are_validated_and_applied(start_plant):
    node = start_plant(running=False, command_timeout_s=0.05, run_duration_s=2.0)
    assert node._timeout_ns == 50_000_000 and not node._running and node.run_ticks == 2000
    (result,) = node.set_parameters([Parameter("command_timeout_s", value=20.0)])
    assert not result.successful
    assert result.reason == "command_timeout_s: must be < 10.0, got 20.0"
    assert node._timeout_ns == 50_000_000
    (result,) = node.set_parameters([Parameter("command_timeout_s", value=0.03)])
    assert result.successful and node._timeout_ns == 30_000_000
    assert node.params.command_timeout_s == 0.03
    (result,) = node.set_parameters([Parameter("running", value="yes")])
    assert not result.successful and result.reason.startswith("running: expected true")
    # nothing matched (no controller, no reader): the run may not start
    (result,) = node.set_parameters([Parameter("running", value=True)])
    assert not result.successful
    assert result.reason == (
        "not matched yet: 0/1 position readers, 0/0 truth readers, 0/1 command writers"
    )
    assert not node._running
    for name in FIXED_PARAMETERS:
        (result,) = node.set_parameters([Parameter(name, value=node.get_parameter(name).value)])
        assert not result.successful and "read-only" in result.reason
    result = node.set_parameters_atomically(
        [Parameter("start_min_position_subscribers", value=0), Parameter("running", value=False)]
    )
    assert result.successful and node.params.start_min_position_subscribers == 0
