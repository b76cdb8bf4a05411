"""rosbag2-compatible (ROS 2 Jazzy, MCAP storage) bag writer. Pure Python, no rclpy.

A bag is a directory ``<name>/`` holding ``<name>_0.mcap`` (and ``<name>_1.mcap``, ... when
split by ``max_file_duration_s``, as ``ros2 bag record --max-bag-duration`` does: each file
is a complete MCAP file with its own summary, so memory stays bounded however long the
recording) and ``metadata.yaml``:

* MCAP profile ``ros2``; chunked (zstd, else lz4, else uncompressed), with chunk, message
  and metadata indexes, statistics and summary offsets.
* One schema per type: name ``pkg/msg/Name``, encoding ``ros2msg``, data = concatenated
  ``.msg`` definitions (see :mod:`rollservo_msgs_util.bag.msgdefs`).
* One channel per topic: message encoding ``cdr``, metadata ``offered_qos_profiles``
  (YAML string) and ``topic_type_hash`` (``RIHS01_<hex>``).
* Messages: ``log_time`` = receive time, ``publish_time`` = send time (ns since epoch),
  ``sequence`` = 1, 2, ... per channel.
* On close, a ``rosbag2`` metadata record with ``serialized_metadata`` (as rosbag2's
  ``update_metadata``), the summary, and the final ``metadata.yaml``.

Crash safety: every ``flush_interval_s`` (checked on each :meth:`write` and by
:meth:`flush_if_due`, which a recorder calls from a timer) the open chunk is closed and
written, the file object flushed to the OS, and ``metadata.yaml`` rewritten atomically with
the counts of the flushed messages. A process killed with SIGKILL therefore leaves an MCAP
file readable up to its last complete chunk (no summary) and a ``metadata.yaml`` that
matches it (or, if killed between the two writes, lags it by one interval).
"""

from __future__ import annotations

import importlib.util
import os
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, TypeVar

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from rollservo_msgs_util.bag.errors import BagError
from rollservo_msgs_util.bag.metadata import (
    UNSET_START_NS,
    BagMetadata,
    FileMetadata,
    TopicMetadata,
    render_serialized_metadata,
    write_metadata_yaml,
)
from rollservo_msgs_util.bag.msgdefs import (
    full_type_name,
    message_definition,
    type_description_hash,
)
from rollservo_msgs_util.bag.qos import QosProfile, dump_qos_profiles

DEFAULT_FLUSH_INTERVAL_S = 0.5
"""Longest time written messages stay in memory only, s (what a kill -9 loses at most)."""

LIBRARY = f"rollservo_msgs_util.bag; {LIBRARY_IDENTIFIER}"

_R = TypeVar("_R")

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_COMPRESSION_MODULE = {"zstd": "zstandard", "lz4": "lz4"}


def available_compression() -> str:
    """Return the best chunk compression the installed ``mcap`` can write: zstd, lz4 or none."""
    for name in ("zstd", "lz4"):
        if importlib.util.find_spec(_COMPRESSION_MODULE[name]) is not None:
            return name
    return "none"


@dataclass
class _Topic:
    meta: TopicMetadata
    channel_id: int
    channel_metadata: dict[str, str]
    count: int = 0


class Rosbag2McapWriter:
    """Write a rosbag2 (Jazzy, MCAP) bag directory.

    Parameters
    ----------
    bag_dir : str or Path
        Bag directory to create. It must not exist, or be an empty directory.
    compression : {"auto", "zstd", "lz4", "none"}
        Chunk compression; ``auto`` picks :func:`available_compression`.
    chunk_size : int
        Uncompressed chunk size in bytes at which a chunk is closed early.
    flush_interval_s : float
        Longest time in s that written messages stay only in memory.
    max_file_duration_s : float
        > 0: a message logged this long or longer after the first of the current file
        starts the next file (the MCAP writer keeps one index entry per chunk in memory
        until its file is finished: about 27 MB an hour at 10 chunks a second). 0: one file.
    custom_data : mapping of str to str, optional
        Written as ``custom_data`` in ``metadata.yaml``.

    Examples
    --------
    >>> with Rosbag2McapWriter("out/run1") as bag:                       # doctest: +SKIP
    ...     bag.add_topic("/x", "std_msgs/msg/Float64", [QosProfile()])
    ...     bag.write("/x", cdr_bytes, log_time_ns=time.time_ns())
    """

    def __init__(
        self,
        bag_dir: str | os.PathLike[str],
        *,
        compression: str = "auto",
        chunk_size: int = 1024 * 1024,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        max_file_duration_s: float = 0.0,
        custom_data: Mapping[str, str] | None = None,
    ) -> None:
        if compression == "auto":
            compression = available_compression()
        if compression not in _COMPRESSION:
            raise BagError(f"unknown compression {compression!r} (zstd, lz4, none, auto)")
        if (
            compression != "none"
            and importlib.util.find_spec(_COMPRESSION_MODULE[compression]) is None
        ):
            raise BagError(
                f"compression {compression!r} needs the Python package "
                f"{_COMPRESSION_MODULE[compression]!r}"
            )
        if not max_file_duration_s >= 0.0:
            raise BagError(f"max_file_duration_s must be >= 0 s, got {max_file_duration_s!r}")
        self.bag_dir = Path(bag_dir).absolute()
        self.compression = compression
        self._chunk_size = chunk_size
        self._flush_interval_s = flush_interval_s
        self._max_file_ns = int(max_file_duration_s * 1e9)
        self._custom_data = dict(custom_data or {})
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._schema_texts: dict[str, bytes] = {}
        self._file: BinaryIO | None = None
        self._mcap: Writer | None = None
        self._finished_files: list[FileMetadata] = []
        self._file_start_ns = UNSET_START_NS
        self._file_end_ns = 0
        self._file_count = 0
        self._start_ns = UNSET_START_NS
        self._end_ns = 0
        self._pending = 0
        self._last_flush = 0.0
        self._closed = False
        self._failed = False

    # -- lifecycle -------------------------------------------------------------------------

    def open(self) -> "Rosbag2McapWriter":
        """Create the directory and the MCAP file, write header and ``metadata.yaml``.

        Raises
        ------
        BagError
            If the directory exists and is not empty, or cannot be created or written.
        """
        if self._mcap is not None or self._closed:
            raise BagError(f"bag {self.bag_dir} is already open or closed")
        if self.bag_dir.exists() and (not self.bag_dir.is_dir() or any(self.bag_dir.iterdir())):
            raise BagError(f"bag directory {self.bag_dir} already exists and is not empty")
        try:
            self.bag_dir.mkdir(parents=True, exist_ok=True)
            self._open_file()
            write_metadata_yaml(self.bag_dir, self._metadata())
        except OSError as err:
            self._fail()
            where = (
                f" ({err.filename})" if err.filename and Path(err.filename) != self.bag_dir else ""
            )
            raise BagError(
                f"cannot create bag {self.bag_dir}: {err.strerror or err}{where}"
            ) from None
        self._last_flush = time.monotonic()
        return self

    def close(self) -> None:
        """Write the ``rosbag2`` metadata record, the summary and the final ``metadata.yaml``.

        Idempotent. After a write error the file is closed without a summary.

        Raises
        ------
        BagError
            If finishing the file fails (e.g. disk full).
        """
        if self._closed or self._mcap is None:
            self._closed = True
            return
        self._closed = True
        if self._failed:
            self._close_file()
            return
        try:
            meta = self._metadata()
            self._finish_file(meta)
            write_metadata_yaml(self.bag_dir, meta)
        except OSError as err:
            self._fail()
            raise BagError(f"cannot finish bag {self.bag_dir}: {err.strerror or err}") from None

    def __enter__(self) -> "Rosbag2McapWriter":
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- topics and messages ---------------------------------------------------------------

    def add_topic(
        self,
        name: str,
        type_name: str,
        offered_qos_profiles: Iterable[QosProfile] = (),
        type_hash: str | None = None,
        message_definition_text: str | None = None,
    ) -> None:
        """Register a topic (MCAP schema if new, and channel).

        Parameters
        ----------
        name : str
            Topic name, e.g. ``/joint_states``.
        type_name : str
            ``pkg/msg/Name``.
        offered_qos_profiles : iterable of QosProfile
            QoS offered by the topic's publishers.
        type_hash : str, optional
            ``RIHS01_<hex>``; default: the installed type description's hash.
        message_definition_text : str, optional
            ``ros2msg`` schema text; default: built from the installed ``.msg`` files.

        Raises
        ------
        BagError
            If the topic exists, the bag is not open, or the type is not installed.
        """
        self._check_open()
        if name in self._topics:
            raise BagError(f"topic {name!r} already added to bag {self.bag_dir}")
        type_name = full_type_name(type_name)
        if type_hash is None:
            type_hash = type_description_hash(type_name)
        profiles = tuple(offered_qos_profiles)
        if type_name not in self._schema_texts:
            text = (
                message_definition(type_name)
                if message_definition_text is None
                else message_definition_text
            )
            self._schema_texts[type_name] = text.encode("utf-8")
            self._guard(lambda: self._register_schema(type_name))
        entry = _Topic(
            TopicMetadata(name, type_name, profiles, type_hash),
            -1,
            {"offered_qos_profiles": dump_qos_profiles(profiles), "topic_type_hash": type_hash},
        )
        self._guard(lambda: self._register_channel(name, entry))
        self._topics[name] = entry

    def write(
        self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Append one serialized (CDR) message.

        Parameters
        ----------
        topic : str
            A topic registered with :meth:`add_topic`.
        data : bytes
            The serialized message exactly as received (never re-serialised).
        log_time_ns : int
            Receive time in ns since the epoch.
        publish_time_ns : int, optional
            Send (source) time in ns since the epoch; default ``log_time_ns``.

        Raises
        ------
        BagError
            If the topic is unknown, the bag not open, or the file cannot be written.
        """
        self._check_open()
        entry = self._topics.get(topic)
        if entry is None:
            raise BagError(f"topic {topic!r} was not added to bag {self.bag_dir}")
        if (
            self._max_file_ns
            and self._file_count
            and (log_time_ns - self._file_start_ns >= self._max_file_ns)
        ):
            self._guard(self._next_file)
        entry.count += 1
        self._guard(
            lambda: self._writer.add_message(
                channel_id=entry.channel_id,
                log_time=log_time_ns,
                data=data,
                publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
                sequence=entry.count % 2**32,
            )
        )
        self._start_ns = min(self._start_ns, log_time_ns)
        self._end_ns = max(self._end_ns, log_time_ns)
        self._file_start_ns = min(self._file_start_ns, log_time_ns)
        self._file_end_ns = max(self._file_end_ns, log_time_ns)
        self._file_count += 1
        self._pending += 1
        if time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk, flush the file to the OS and rewrite ``metadata.yaml``.

        Raises
        ------
        BagError
            If the file cannot be written.
        """
        self._check_open()
        self._guard(self._writer.flush)
        self._guard(lambda: write_metadata_yaml(self.bag_dir, self._metadata()))
        self._pending = 0
        self._last_flush = time.monotonic()

    def flush_if_due(self) -> bool:
        """Flush if messages are pending and ``flush_interval_s`` has passed; return if it did."""
        if self._pending and time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()
            return True
        return False

    # -- state -----------------------------------------------------------------------------

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written per topic, in topic creation order."""
        return {name: entry.count for name, entry in self._topics.items()}

    @property
    def message_count(self) -> int:
        """Messages written in total."""
        return sum(entry.count for entry in self._topics.values())

    @property
    def topic_types(self) -> dict[str, str]:
        """Type name per topic."""
        return {name: entry.meta.type for name, entry in self._topics.items()}

    @property
    def is_open(self) -> bool:
        """True between :meth:`open` and :meth:`close`."""
        return self._mcap is not None and not self._closed

    # -- internals -------------------------------------------------------------------------

    @property
    def mcap_path(self) -> Path:
        """The MCAP file being written (the last one once closed)."""
        return self.bag_dir / f"{self.bag_dir.name}_{len(self._finished_files)}.mcap"

    @property
    def mcap_paths(self) -> list[Path]:
        """Every MCAP file of the bag so far, in order."""
        return [self.bag_dir / f.path for f in self._finished_files] + [self.mcap_path]

    def _metadata(self) -> BagMetadata:
        topics = tuple(
            TopicMetadata(
                e.meta.name,
                e.meta.type,
                e.meta.offered_qos_profiles,
                e.meta.type_description_hash,
                e.count,
            )
            for e in self._topics.values()
        )
        duration = self._end_ns - self._start_ns if self._start_ns != UNSET_START_NS else 0
        files = (*self._finished_files, self._current_file())
        return BagMetadata(files, self._start_ns, duration, topics, self._custom_data)

    def _current_file(self) -> FileMetadata:
        started = self._file_start_ns != UNSET_START_NS
        return FileMetadata(
            self.mcap_path.name,
            self._file_start_ns,
            self._file_end_ns - self._file_start_ns if started else 0,
            self._file_count,
        )

    @property
    def _writer(self) -> Writer:
        """The MCAP writer of the current file (set by `_open_file`, never reset to None)."""
        assert self._mcap is not None, "bag not open"
        return self._mcap

    def _open_file(self) -> None:
        """Create `mcap_path`, write its header and every schema and channel so far."""
        self._file = file = open(self.mcap_path, "xb")
        self._mcap = mcap = Writer(
            file,
            chunk_size=self._chunk_size,
            compression=_COMPRESSION[self.compression],
            index_types=IndexType.ALL,
        )
        mcap.start(profile="ros2", library=LIBRARY)
        for type_name in self._schema_texts:
            self._register_schema(type_name)
        for name, entry in self._topics.items():
            self._register_channel(name, entry)
        file.flush()

    def _register_schema(self, type_name: str) -> None:
        self._schemas[type_name] = self._writer.register_schema(
            name=type_name, encoding="ros2msg", data=self._schema_texts[type_name]
        )

    def _register_channel(self, name: str, entry: _Topic) -> None:
        entry.channel_id = self._writer.register_channel(
            topic=name,
            message_encoding="cdr",
            schema_id=self._schemas[entry.meta.type],
            metadata=entry.channel_metadata,
        )

    def _finish_file(self, meta: BagMetadata) -> None:
        """The ``rosbag2`` metadata record (`meta`) and the summary; synced and closed."""
        self._writer.add_metadata(
            "rosbag2", {"serialized_metadata": render_serialized_metadata(meta)}
        )
        self._writer.finish()
        file = self._file
        assert file is not None, "bag file not open"  # reset only by _close_file / _fail
        file.flush()
        os.fsync(file.fileno())
        self._close_file()

    def _next_file(self) -> None:
        """Finish the current file and continue in ``<name>_<index + 1>.mcap``."""
        self._finish_file(self._metadata())
        self._finished_files.append(self._current_file())
        self._file_start_ns, self._file_end_ns, self._file_count = UNSET_START_NS, 0, 0
        self._open_file()
        write_metadata_yaml(self.bag_dir, self._metadata())

    def _check_open(self) -> None:
        if not self.is_open:
            raise BagError(f"bag {self.bag_dir} is not open")
        if self._failed:
            raise BagError(f"bag {self.bag_dir} had a write error and is unusable")

    def _guard(self, action: Callable[[], _R]) -> _R:
        try:
            return action()
        except OSError as err:
            self._fail()
            raise BagError(f"writing bag {self.bag_dir} failed: {err.strerror or err}") from None

    def _fail(self) -> None:
        self._failed = True
        self._close_file()

    def _close_file(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass
            self._file = None
