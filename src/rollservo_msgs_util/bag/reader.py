"""Read rosbag2 MCAP bags: a bag directory (with or without ``metadata.yaml``) or a bare
``.mcap`` file.

Complete files are read through their summary in log-time order. Files without a summary
(recorder killed, or written without one) are scanned record by record in file order; a
file that ends inside a record is read up to the last complete record (for chunked files:
the last complete chunk) and a :class:`BagTruncatedWarning` says where it stops.
Anything else that is wrong raises a one-line :class:`BagError` naming the path.
"""

from __future__ import annotations

import io
import os
import struct
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema
from mcap.stream_reader import breakup_chunk

try:
    from zstandard import ZstdError as _ZstdError
except ImportError:  # mcap then cannot read zstd chunks either
    ZstdError: type[Exception] = McapError
else:
    ZstdError = _ZstdError

from rollservo_msgs_util.bag.errors import BagError, BagTruncatedWarning
from rollservo_msgs_util.bag.metadata import METADATA_FILE, load_metadata_yaml
from rollservo_msgs_util.bag.msgdefs import get_message_class
from rollservo_msgs_util.bag.qos import QosProfile, parse_qos_profiles

MAGIC = b"\x89MCAP0\r\n"
_FOOTER_LEN = 1 + 8 + 20  # opcode, record length, summary_start/summary_offset_start/crc
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
# What mcap's parsers and the chunk decompressors raise on malformed bytes.
_DECODE_ERRORS = (
    McapError,
    ZstdError,
    struct.error,
    ValueError,
    RuntimeError,
    KeyError,
    UnicodeDecodeError,
)


@dataclass(frozen=True)
class BagMessage:
    """One recorded message.

    Attributes
    ----------
    topic, type : str
        Topic name and ``pkg/msg/Name``.
    log_time_ns, publish_time_ns : int
        Receive and send time in ns since the epoch.
    data : bytes
        The serialized (CDR) message as recorded.
    sequence : int
        MCAP sequence number (1, 2, ... per topic for bags of this package).
    """

    topic: str
    type: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    sequence: int


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag.

    Attributes
    ----------
    name, type : str
        Topic name and ``pkg/msg/Name``.
    message_count : int
        Readable messages of the topic.
    serialization_format : str
        MCAP message encoding, ``cdr``.
    offered_qos_profiles : tuple of QosProfile
        QoS offered by the recorded publishers.
    type_description_hash : str
        ``RIHS01_<hex>`` or ``""`` if the bag does not say.
    message_definition : str
        Schema data (``ros2msg`` text).
    """

    name: str
    type: str
    message_count: int
    serialization_format: str
    offered_qos_profiles: tuple[QosProfile, ...]
    type_description_hash: str
    message_definition: str


@dataclass
class _FileIndex:
    path: Path
    complete: bool
    indexed: bool
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    counts: dict[int, int]
    start_ns: int | None
    end_ns: int | None


def _bag_error(path: Path, err: BaseException) -> BagError:
    text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return BagError(f"corrupt MCAP file {path}: {text}")


class BagReader:
    """Open a bag for reading.

    Parameters
    ----------
    path : str or Path
        A bag directory or a ``.mcap`` file.

    Attributes
    ----------
    path : Path
        As given, absolute.
    files : list of Path
        The MCAP files, in bag order.
    metadata : dict or None
        ``rosbag2_bagfile_information`` from ``metadata.yaml``, if present.
    truncated : bool
        True if a file ended inside a record (see :class:`BagTruncatedWarning`).
    topics : dict of str to TopicInfo
        The bag's topics, with readable message counts.

    Raises
    ------
    BagError
        If the path does not exist, is not a bag, or a file is not a readable MCAP file.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path).absolute()
        self.metadata: dict[str, Any] | None = None
        self.files = self._resolve_files()
        self.truncated = False
        self._index = [self._index_file(p) for p in self.files]
        self.topics = self._collect_topics()

    # -- public ----------------------------------------------------------------------------

    @property
    def message_count(self) -> int:
        """Readable messages in total."""
        return sum(t.message_count for t in self.topics.values())

    @property
    def start_time_ns(self) -> int | None:
        """Smallest log time in ns, None if the bag has no messages."""
        starts = [i.start_ns for i in self._index if i.start_ns is not None]
        return min(starts) if starts else None

    @property
    def end_time_ns(self) -> int | None:
        """Largest log time in ns, None if the bag has no messages."""
        ends = [i.end_ns for i in self._index if i.end_ns is not None]
        return max(ends) if ends else None

    @property
    def size_bytes(self) -> int:
        """Total size of the MCAP files in bytes."""
        return sum(p.stat().st_size for p in self.files)

    def messages(
        self, topics: Iterable[str] | None = None, *, log_time_order: bool = True
    ) -> Iterator[BagMessage]:
        """Iterate over the messages, file by file (log-time order within complete files).

        Parameters
        ----------
        topics : iterable of str, optional
            Only these topics; default all.
        log_time_order : bool
            False: the order in the file, read linearly chunk by chunk (about twice as
            fast, and memory stays one chunk however long the bag: mcap's seeking reader
            decompressed every chunk before the first message); messages of one topic
            still come in the order they were written.

        Raises
        ------
        BagError
            On iteration: if a requested topic is not in the bag, or a file is corrupt.
        """
        wanted = None
        if topics is not None:
            wanted = set(topics)
            missing = sorted(wanted - set(self.topics))
            if missing:
                raise BagError(
                    f"topic {missing[0]!r} is not in bag {self.path} "
                    f"(topics: {', '.join(sorted(self.topics)) or 'none'})"
                )
        for index in self._index:
            yield from self._file_messages(index, wanted, log_time_order)

    def deserialize(self, message: BagMessage) -> Any:
        """Deserialise a message with rclpy into its generated Python class.

        Raises
        ------
        BagError
            If the type is not installed or the bytes do not deserialise.
        """
        return deserialize(message.data, message.type, topic=message.topic)

    # -- opening ---------------------------------------------------------------------------

    def _resolve_files(self) -> list[Path]:
        path = self.path
        if not path.exists():
            raise BagError(f"no such bag: {path}")
        if path.is_file():
            return [path]
        meta_path = path / METADATA_FILE
        if meta_path.is_file():
            self.metadata = load_metadata_yaml(meta_path)
            storage = self.metadata.get("storage_identifier")
            if storage != "mcap":
                raise BagError(f"bag {path} uses storage {storage!r}; only mcap is supported")
            if self.metadata.get("compression_format"):
                raise BagError(
                    f"bag {path} uses file compression "
                    f"{self.metadata['compression_format']!r}; not supported"
                )
            files = [path / str(p) for p in self.metadata["relative_file_paths"]]
            missing = [f for f in files if not f.is_file()]
            if missing:
                raise BagError(
                    f"bag {path}: {missing[0].name} listed in {METADATA_FILE} does not exist"
                )
            return files
        files = sorted(path.glob("*.mcap"))
        if not files:
            raise BagError(f"not a rosbag2 bag: {path} has no {METADATA_FILE} and no .mcap file")
        return files

    def _index_file(self, path: Path) -> _FileIndex:
        try:
            with open(path, "rb") as handle:
                size = os.fstat(handle.fileno()).st_size
                if handle.read(len(MAGIC)) != MAGIC:
                    raise BagError(f"not an MCAP file: {path} (bad magic)")
                complete = False
                if size >= 2 * len(MAGIC) + _FOOTER_LEN:
                    handle.seek(size - len(MAGIC))
                    complete = handle.read(len(MAGIC)) == MAGIC
                if complete:
                    handle.seek(0)
                    seeking = SeekingReader(handle)
                    if seeking.get_header().profile != "ros2":
                        raise BagError(f"{path} is an MCAP file but not of profile ros2")
                    summary = seeking.get_summary()
                    if summary is not None and summary.statistics is not None:
                        stats = summary.statistics
                        has = stats.message_count > 0
                        return _FileIndex(
                            path,
                            True,
                            True,
                            dict(summary.schemas),
                            dict(summary.channels),
                            dict(stats.channel_message_counts),
                            stats.message_start_time if has else None,
                            stats.message_end_time if has else None,
                        )
                return self._scan_index(path, handle, size, complete)
        except OSError as err:
            raise BagError(f"cannot read {path}: {err.strerror}") from None
        except _DECODE_ERRORS as err:
            if isinstance(err, BagError):
                raise
            raise _bag_error(path, err) from None

    def _scan_index(
        self, path: Path, handle: io.BufferedReader, size: int, complete: bool
    ) -> _FileIndex:
        index = _FileIndex(path, complete, False, {}, {}, {}, None, None)
        for record in self._records(index, handle, size):
            if isinstance(record, Message):
                index.counts[record.channel_id] = index.counts.get(record.channel_id, 0) + 1
                t = record.log_time
                index.start_ns = t if index.start_ns is None else min(index.start_ns, t)
                index.end_ns = t if index.end_ns is None else max(index.end_ns, t)
        return index

    def _records(self, index: _FileIndex, handle: io.BufferedReader, size: int) -> Iterator[Any]:
        """Yield Schema/Channel/Message records in file order, chunks expanded.

        Schemas and channels are also stored into ``index``. Stops at the footer, or
        with a warning at a record that the file ends inside of.
        """
        handle.seek(len(MAGIC))
        offset = len(MAGIC)
        while True:
            head = handle.read(9)
            opcode, length = struct.unpack("<BQ", head) if len(head) == 9 else (None, 0)
            if offset == len(MAGIC) and opcode != Opcode.HEADER:
                raise BagError(f"corrupt MCAP file {index.path}: no header record")
            if opcode is None:
                if head or not index.complete:
                    self._warn_truncated(index.path, offset, size)
                return
            if opcode not in _KNOWN_OPCODES and opcode < 0x80:
                raise BagError(
                    f"corrupt MCAP file {index.path}: invalid record opcode "
                    f"{opcode:#04x} at byte {offset}"
                )
            if offset + 9 + length > size:
                self._warn_truncated(index.path, offset, size)
                return
            body = handle.read(length)
            offset += 9 + length
            stream = ReadDataStream(io.BytesIO(body))
            if opcode == Opcode.HEADER:
                if Header.read(stream).profile != "ros2":
                    raise BagError(f"{index.path} is an MCAP file but not of profile ros2")
                continue
            if opcode == Opcode.FOOTER:
                Footer.read(stream)
                return
            if opcode == Opcode.CHUNK:
                inner = breakup_chunk(Chunk.read(stream), validate_crc=True)
            elif opcode == Opcode.SCHEMA:
                inner = [Schema.read(stream)]
            elif opcode == Opcode.CHANNEL:
                inner = [Channel.read(stream)]
            elif opcode == Opcode.MESSAGE:
                inner = [Message.read(stream, length)]
            else:
                continue
            for record in inner:
                if isinstance(record, Schema):
                    index.schemas[record.id] = record
                elif isinstance(record, Channel):
                    index.channels[record.id] = record
                yield record

    def _warn_truncated(self, path: Path, offset: int, size: int) -> None:
        self.truncated = True
        warnings.warn(
            BagTruncatedWarning(
                f"{path} is truncated (no summary; recorder killed?): reading {offset} of "
                f"{size} bytes, up to the last complete chunk"
            ),
            stacklevel=4,
        )

    def _collect_topics(self) -> dict[str, TopicInfo]:
        topics: dict[str, TopicInfo] = {}
        for index in self._index:
            for cid, channel in index.channels.items():
                schema = index.schemas.get(channel.schema_id)
                if schema is None:
                    raise BagError(f"{index.path}: channel {channel.topic!r} has no schema")
                count = index.counts.get(cid, 0)
                previous = topics.get(channel.topic)
                if previous is not None:
                    count += previous.message_count
                topics[channel.topic] = TopicInfo(
                    name=channel.topic,
                    type=schema.name,
                    message_count=count,
                    serialization_format=channel.message_encoding,
                    offered_qos_profiles=tuple(
                        parse_qos_profiles(channel.metadata.get("offered_qos_profiles"))
                    ),
                    type_description_hash=channel.metadata.get("topic_type_hash", ""),
                    message_definition=schema.data.decode("utf-8", errors="replace"),
                )
        return topics

    # -- iteration -------------------------------------------------------------------------

    def _file_messages(
        self, index: _FileIndex, wanted: set[str] | None, log_time_order: bool
    ) -> Iterator[BagMessage]:
        try:
            with open(index.path, "rb") as handle:
                if index.indexed and log_time_order:
                    reader = SeekingReader(handle, validate_crcs=True)
                    for schema, channel, msg in reader.iter_messages(topics=wanted):
                        yield BagMessage(
                            channel.topic,
                            schema.name if schema else "",
                            msg.log_time,
                            msg.publish_time,
                            msg.data,
                            msg.sequence,
                        )
                    return
                size = os.fstat(handle.fileno()).st_size
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", BagTruncatedWarning)
                    for record in self._records(index, handle, size):
                        if not isinstance(record, Message):
                            continue
                        channel = index.channels[record.channel_id]
                        if wanted is not None and channel.topic not in wanted:
                            continue
                        schema = index.schemas[channel.schema_id]
                        yield BagMessage(
                            channel.topic,
                            schema.name,
                            record.log_time,
                            record.publish_time,
                            record.data,
                            record.sequence,
                        )
        except OSError as err:
            raise BagError(f"cannot read {index.path}: {err.strerror}") from None
        except _DECODE_ERRORS as err:
            if isinstance(err, BagError):
                raise
            raise _bag_error(index.path, err) from None


def deserialize(data: bytes, type_name: str, topic: str = "") -> Any:
    """Deserialise CDR ``data`` of ``type_name`` with rclpy.

    Raises
    ------
    BagError
        If the type is not installed or the data does not deserialise.
    """
    from rclpy.serialization import deserialize_message

    cls = get_message_class(type_name)
    try:
        return deserialize_message(data, cls)
    except Exception as err:  # rclpy raises plain RuntimeError/TypeError from C
        where = f" on topic {topic!r}" if topic else ""
        raise BagError(f"cannot deserialise {type_name}{where}: {err}") from None
