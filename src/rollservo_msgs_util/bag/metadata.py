"""rosbag2 ``metadata.yaml`` (bag metadata version 9, ROS 2 Jazzy): model, writer, loader.

The text is laid out as yaml-cpp emits it from rosbag2 (2-space indent, sequences
indented under their key, ``""`` for empty strings, ``~`` for empty ``custom_data``,
``[]`` for an empty QoS list), so a bag written here is byte-comparable with one from
``ros2 bag record``.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from rollservo_msgs_util.bag.errors import BagError
from rollservo_msgs_util.bag.qos import QosProfile, qos_yaml_lines

METADATA_VERSION = 9
METADATA_FILE = "metadata.yaml"
ROS_DISTRO = "jazzy"
UNSET_START_NS = 2**63 - 1
"""``starting_time`` rosbag2 writes for a bag without messages (time_point max)."""

_PLAIN = re.compile(r"^[A-Za-z0-9_/][A-Za-z0-9_/.\-]*$")
_YAML_SPECIAL = re.compile(
    r"^(?:~|null|Null|NULL|true|True|TRUE|false|False|FALSE|yes|Yes|YES|no|No|NO|on|On|ON|"
    r"off|Off|OFF|[-+]?(?:\d[\d_]*)?\.?\d*(?:[eE][-+]?\d+)?)$"
)


def yaml_scalar(text: str) -> str:
    """Render a string scalar: plain when unambiguous, else double-quoted."""
    if text and _PLAIN.match(text) and not _YAML_SPECIAL.match(text):
        return text
    return json.dumps(text, ensure_ascii=False)


@dataclass(frozen=True)
class TopicMetadata:
    """Per-topic entry of ``topics_with_message_count``.

    Attributes
    ----------
    name : str
        Fully qualified topic name.
    type : str
        ``pkg/msg/Name``.
    offered_qos_profiles : tuple of QosProfile
        QoS offered by the publishers seen when recording started.
    type_description_hash : str
        ``RIHS01_<hex>``.
    message_count : int
        Messages of the topic in the bag.
    serialization_format : str
        Always ``cdr`` for rmw DDS implementations.
    """

    name: str
    type: str
    offered_qos_profiles: tuple[QosProfile, ...]
    type_description_hash: str
    message_count: int = 0
    serialization_format: str = "cdr"


@dataclass(frozen=True)
class FileMetadata:
    """One entry of ``files``: an MCAP file of the bag and the messages in it.

    Attributes
    ----------
    path : str
        The file name, relative to the bag directory (``<bag>_<index>.mcap``).
    starting_time_ns, duration_ns, message_count : int
        As in `BagMetadata`, for this file's messages.
    """

    path: str
    starting_time_ns: int = UNSET_START_NS
    duration_ns: int = 0
    message_count: int = 0


@dataclass(frozen=True)
class BagMetadata:
    """The ``rosbag2_bagfile_information`` of an MCAP bag.

    Attributes
    ----------
    files : tuple of FileMetadata
        The MCAP files in order (more than one when the recording was split).
    starting_time_ns : int
        Smallest log (receive) time in ns since the epoch; ``UNSET_START_NS`` if empty.
    duration_ns : int
        Largest minus smallest log time in ns.
    topics : tuple of TopicMetadata
        In creation order.
    custom_data : mapping of str to str
        Free key/value data (``custom_data`` in rosbag2).
    """

    files: tuple[FileMetadata, ...]
    starting_time_ns: int = UNSET_START_NS
    duration_ns: int = 0
    topics: tuple[TopicMetadata, ...] = ()
    custom_data: Mapping[str, str] = field(default_factory=dict)

    @property
    def message_count(self) -> int:
        """Total number of messages."""
        return sum(t.message_count for t in self.topics)


def _body_lines(meta: BagMetadata) -> list[str]:
    count = meta.message_count
    lines = [
        f"version: {METADATA_VERSION}",
        "storage_identifier: mcap",
        "duration:",
        f"  nanoseconds: {meta.duration_ns}",
        "starting_time:",
        f"  nanoseconds_since_epoch: {meta.starting_time_ns}",
        f"message_count: {count}",
    ]
    if meta.topics:
        lines.append("topics_with_message_count:")
        for topic in meta.topics:
            lines += [
                "  - topic_metadata:",
                f"      name: {yaml_scalar(topic.name)}",
                f"      type: {yaml_scalar(topic.type)}",
                f"      serialization_format: {yaml_scalar(topic.serialization_format)}",
            ]
            if topic.offered_qos_profiles:
                lines.append("      offered_qos_profiles:")
                lines += qos_yaml_lines(topic.offered_qos_profiles, 8)
            else:
                lines.append("      offered_qos_profiles: []")
            lines += [
                f"      type_description_hash: {yaml_scalar(topic.type_description_hash)}",
                f"    message_count: {topic.message_count}",
            ]
    else:
        lines.append("topics_with_message_count: []")
    lines += ['compression_format: ""', 'compression_mode: ""', "relative_file_paths:"]
    lines += [f"  - {yaml_scalar(f.path)}" for f in meta.files]
    lines.append("files:")
    for f in meta.files:
        lines += [
            f"  - path: {yaml_scalar(f.path)}",
            "    starting_time:",
            f"      nanoseconds_since_epoch: {f.starting_time_ns}",
            "    duration:",
            f"      nanoseconds: {f.duration_ns}",
            f"    message_count: {f.message_count}",
        ]
    if meta.custom_data:
        lines.append("custom_data:")
        lines += [f"  {yaml_scalar(k)}: {yaml_scalar(v)}" for k, v in meta.custom_data.items()]
    else:
        lines.append("custom_data: ~")
    lines.append(f"ros_distro: {ROS_DISTRO}")
    return lines


def render_metadata_yaml(meta: BagMetadata) -> str:
    """Return the text of ``metadata.yaml``."""
    body = ["  " + line for line in _body_lines(meta)]
    return "\n".join(["rosbag2_bagfile_information:", *body])


def render_serialized_metadata(meta: BagMetadata) -> str:
    """Return the ``serialized_metadata`` value of the MCAP ``rosbag2`` metadata record.

    rosbag2 Jazzy reads the metadata version from it; without it, it parses the
    channels' QoS strings as version 8 (integers) and fails.
    """
    return "\n".join(_body_lines(meta))


def write_metadata_yaml(bag_dir: Path, meta: BagMetadata) -> None:
    """Write ``bag_dir/metadata.yaml`` atomically (temporary file, then rename).

    Raises
    ------
    OSError
        If the file cannot be written.
    """
    target = bag_dir / METADATA_FILE
    tmp = bag_dir / (METADATA_FILE + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as handle:
            handle.write(render_metadata_yaml(meta))
        os.replace(tmp, target)
    except OSError:
        tmp.unlink(missing_ok=True)  # a full disk leaves no half-written file behind
        raise


def load_metadata_yaml(path: Path) -> dict[str, Any]:
    """Load and check ``metadata.yaml``; return its ``rosbag2_bagfile_information`` map.

    Raises
    ------
    BagError
        If the file is unreadable, not YAML, or not rosbag2 metadata.
    """
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise BagError(f"cannot read {path}: {err.strerror}") from None
    except UnicodeDecodeError as err:
        raise BagError(
            f"{path} is not UTF-8 text (byte {err.start}: "
            f"{err.object[err.start : err.start + 1]!r})"
        ) from None
    except yaml.YAMLError as err:
        raise BagError(f"{path} is not YAML: {str(err).splitlines()[0]}") from None
    info = data.get("rosbag2_bagfile_information") if isinstance(data, dict) else None
    if not isinstance(info, dict):
        raise BagError(f"{path} has no rosbag2_bagfile_information")
    paths = info.get("relative_file_paths")
    if not isinstance(paths, Sequence) or isinstance(paths, str) or not paths:
        raise BagError(f"{path} lists no relative_file_paths")
    return info
