"""An external controller (``rollservo-rig --controller external``): the rig without a
controller of ours, waiting for an outside node — any language — that reads
/rollservo/position and answers each sample on /rollservo/valve_command.

What the rig needs from the controller's side besides the commands is done by the
launcher's stand-in (`rollservo_msgs_util.rig.stand_in`, a child process like the
recorder): the latched /rollservo/run_info (`external_run_info`), the reference x_d(t_k)
of every sample on /rollservo/reference (`reference_values`) and the controller's counters
on /diagnostics, as far as the rig can see them. The wire contract:
``docs/guide/external_controller.md``.

This module holds the constants and plain functions (no ROS import at its top), so the
command line can check its arguments without loading rclpy.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from rollservo_msgs_util.ros.lifeline import COMMAND_TOKEN_ENV

if TYPE_CHECKING:  # imported where used: the command line checks without them
    from rollservo_controller.reference import ReferenceParams
    from rollservo_sim.scenario import Scenario

EXTERNAL_CONTROLLER = "external"
"""``--controller`` value of a run whose controller is an outside node; also the
``controller`` of its run_info and metrics."""
STAND_IN_NODE = "rollservo_controller_stand_in"
"""Node name of the launcher's stand-in (`rollservo_msgs_util.rig.stand_in`)."""
STAND_IN_READER = f"{STAND_IN_NODE}_reader"
"""Node of the stand-in's 1 kHz readers (its own, so no executor dispatches them)."""
STAND_IN_MODULE = "rollservo_msgs_util.rig.stand_in"
"""``python -m`` module of the stand-in process."""
DEFAULT_EXTERNAL_TIMEOUT_S = 30.0
"""``--external-timeout``: how long the rig waits, once its own nodes are ready, for an
outside node to subscribe /rollservo/position and publish /rollservo/valve_command."""
MAX_EXTERNAL_TIMEOUT_S = 86400.0
EXTERNAL_SETTLE_S = 0.5
"""Once every endpoint is seen, they must stay so this long before the plant starts: the
outside writer matches the plant's and the recorder's readers on its own side, which the
launcher cannot see (so the bag holds the answer to sample 0)."""
GUIDE = "docs/guide/external_controller.md"


class NoExternalControllerError(RuntimeError):
    """No outside node subscribed the position and published valve commands in time."""


def token_problem(environ: Mapping[str, str]) -> str | None:
    """Why external mode cannot start with this environment (no command token), or None.

    A random token per run (what the launcher makes for its own controller) would have to
    reach the outside node before it answers sample 0: printed, a script would have to
    parse it and start the node after the launcher, within the start-up timeout, and it
    would end up in terminal logs. A token the user sets is what two hosts use already,
    works from any language, and is set before either side starts.
    """
    if environ.get(COMMAND_TOKEN_ENV):
        return None
    return (
        f"--controller external needs the run's command token: set {COMMAND_TOKEN_ENV} "
        f"(e.g. export {COMMAND_TOKEN_ENV}=$(python3 -c 'import secrets; "
        f"print(secrets.token_hex(8))')) for the launcher and the external node, which "
        f"writes it in header.frame_id of every /rollservo/valve_command ({GUIDE})"
    )


def reference_values(
    params: ReferenceParams, t_s: float
) -> tuple[float, float, float, float, float]:
    """What /rollservo/reference carries for sample time `t_s` in an external run, in
    `rollservo_msgs_util.ros.topics.REFERENCE_FIELDS` order: x_d(t) (the scenario
    reference, computed as our controllers' ``ControllerLoop.reference``: the same bits),
    then r1..r4 = x_d and its exact first three time derivatives (there is no tracking
    differentiator; a step's are 0)."""
    from rollservo_controller.reference import reference_position

    x_d = reference_position(params, t_s)
    if params.kind != "sine":
        return x_d, x_d, 0.0, 0.0, 0.0
    a, w = float(params.amplitude_m), float(params.angular_frequency_rad_s)
    s, c = math.sin(w * t_s), math.cos(w * t_s)
    return x_d, x_d, a * w * c, -a * w * w * s, -a * w**3 * c


def reference_document(params: ReferenceParams) -> dict[str, Any]:
    """The scenario reference as run_info's ``reference`` (JSON-ready): x_d(t) =
    ``offset_m`` + ``amplitude_m`` sin(``angular_frequency_rad_s`` t) for ``sine``,
    + ``amplitude_m`` from ``step_time_s`` on for ``step``, ``offset_m`` for ``constant``."""
    return {
        "kind": str(params.kind),
        "offset_m": float(params.offset_m),
        "amplitude_m": float(params.amplitude_m),
        "angular_frequency_rad_s": float(params.angular_frequency_rad_s),
        "step_time_s": float(params.step_time_s),
    }


def nominal_model(scenario: Scenario) -> tuple[float, float, float, float]:
    """(a1, a2, a3, b0) of the scenario's nominal plant (eq. 5 and the input gain at zero
    load pressure): the ``known_model`` of an external run's run_info. The report computes
    the residual ``f`` with it only where an estimate topic exists, which an external run
    has not."""
    plant = scenario.plant
    a1, a2, a3 = plant.third_order_coefficients()
    return float(a1), float(a2), float(a3), float(plant.input_gain_m_per_s3)


def external_run_info(
    scenario: Scenario,
    *,
    duration_s: float | None,
    command_token: str,
    stamp_origin_ns: int | None,
    valid_from_stamp_ns: int = 0,
    revision: int = 0,
) -> dict[str, Any]:
    """The /rollservo/run_info document of an external run: the fields our controller
    node publishes (`rollservo_msgs_util.ros.run_info.run_info` of
    `rollservo_sim.loop.run_metadata`), ``controller`` = ``external``, ``known_model`` =
    `nominal_model`, plus ``reference`` (`reference_document`), from which an outside
    node computes x_d(t) without reading the scenario file."""
    from rollservo_msgs_util.ros.run_info import run_info
    from rollservo_sim.loop import run_metadata

    doc = run_info(
        run_metadata(scenario, EXTERNAL_CONTROLLER, duration_s=duration_s),
        known_model=nominal_model(scenario),
        command_token=command_token,
        valid_from_stamp_ns=valid_from_stamp_ns,
        stamp_origin_ns=stamp_origin_ns,
        revision=revision,
    )
    doc["reference"] = reference_document(scenario.reference)
    return doc


def _nodes(names: list[str]) -> str:
    return ", ".join(sorted(set(names)))


def missing_endpoints(
    *,
    readers: list[str],
    writers: list[str],
    best_effort_writers: list[str],
    stand_in_matched: bool,
    recorder_subscribed: bool,
) -> str | None:
    """What an external run still waits for (None: nothing), as the end of a sentence
    starting "no external controller: ".

    Parameters
    ----------
    readers, writers : list of str
        Outside nodes that subscribe /rollservo/position, publish /rollservo/valve_command.
    best_effort_writers : list of str
        Those of `writers` whose writer is best effort (the rig needs reliable).
    stand_in_matched : bool
        The stand-in's reliable command reader has matched a writer.
    recorder_subscribed : bool
        The recorder subscribes the valve command topic.
    """
    from rollservo_msgs_util.ros import topics

    if not readers and not writers:
        return f"nothing subscribed {topics.POSITION} and published {topics.COMMAND}"
    if not writers:
        return (
            f"{_nodes(readers)} subscribed {topics.POSITION}, but nothing published "
            f"{topics.COMMAND}"
        )
    if best_effort_writers and not stand_in_matched:
        return (
            f"{_nodes(best_effort_writers)} published {topics.COMMAND} best effort, "
            f"the rig needs a reliable writer"
        )
    if not readers:
        return (
            f"{_nodes(writers)} published {topics.COMMAND}, but nothing subscribed "
            f"{topics.POSITION}"
        )
    if not stand_in_matched:
        return f"the stand-in has not matched the writer of {topics.COMMAND} ({_nodes(writers)})"
    if not recorder_subscribed:
        return f"the recorder does not subscribe {topics.COMMAND} yet"
    return None
