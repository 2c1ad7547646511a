"""Crash-safe MCAP writing and careful reading.

A file is written as ``NAME.partial`` with small chunks (64 KiB: a killed writer loses at most the
chunk in flight) and renamed to ``NAME`` only by ``finish()``, so a complete-looking name always
means a complete file. ``salvage`` rewrites every complete chunk of a truncated file into a valid,
indexed one. ``open_reader`` turns the ways a file can be wrong into one clear error each.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from moddec.common.proto import schema_text

CHUNK_SIZE = 64 * 1024
MAGIC = b"\x89MCAP0\r\n"
PARTIAL = ".partial"


class RecordingError(ValueError):
    """A recording that cannot be read as asked: the message says which file and why."""


@dataclass(frozen=True)
class ChannelSpec:
    topic: str
    encoding: str          # message encoding: "msgpack" or "json"
    schema_name: str
    schema_file: str       # in proto/


class McapFileWriter:
    """One MCAP file with named channels; ``with`` finishes it (and on an exception too, keeping
    the ``.partial`` name so that an interrupted file is never mistaken for a whole one)."""

    def __init__(self, path: Path, channels: list[ChannelSpec], profile: str = "moddec") -> None:
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + PARTIAL)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[bytes] = open(self.partial, "wb")
        self._writer = Writer(self._fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._writer.start(profile=profile, library="moddec")
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        schemas: dict[str, int] = {}
        for spec in channels:
            if spec.schema_name not in schemas:
                schemas[spec.schema_name] = self._writer.register_schema(
                    spec.schema_name, "jsonschema", schema_text(spec.schema_file))
            self._channels[spec.topic] = self._writer.register_channel(spec.topic, spec.encoding, schemas[spec.schema_name])
            self._seq[spec.topic] = 0
        self.finished = False

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def write(self, topic: str, time_ns: int, data: bytes) -> None:
        seq = self._seq[topic]
        self._writer.add_message(self._channels[topic], log_time=time_ns, data=data, publish_time=time_ns, sequence=seq)
        self._seq[topic] = seq + 1

    def finish(self, keep: bool = True) -> Path | None:
        """Close the file; rename it to its final name when ``keep``, delete it otherwise."""
        if self.finished:
            return self.path if keep else None
        self._writer.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self.finished = True
        if keep:
            os.replace(self.partial, self.path)
            return self.path
        self.partial.unlink(missing_ok=True)
        return None

    def abandon(self) -> None:
        """Close without renaming: what was written stays in the ``.partial`` file for salvage.
        Best effort: on a full disk neither the summary nor the last buffer can be written."""
        if not self.finished:
            self.finished = True
            try:
                self._writer.finish()
            except OSError:
                pass
            finally:
                try:
                    self._fh.close()
                except OSError:
                    pass

    def __enter__(self) -> "McapFileWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finish()
        else:
            self.abandon()


def _check_magic(path: Path, fh: IO[bytes]) -> None:
    head = fh.read(len(MAGIC))
    fh.seek(0)
    if head != MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")


@dataclass
class McapContents:
    """Everything in one file, read in order: the data a reader needs without the mcap API."""

    metadata: dict[str, dict[str, str]]
    messages: list[tuple[Schema | None, Channel, Message]]


def read_all(path: Path, topics: set[str] | None = None) -> McapContents:
    """Every metadata record and message of a complete file, or a ``RecordingError`` that says
    whether it is missing, foreign, truncated (with the salvage command to run) or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    with open(path, "rb") as fh:
        _check_magic(path, fh)
        try:
            reader = make_reader(fh)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            messages = list(reader.iter_messages(topics=sorted(topics) if topics else None))
        except (McapError, EOFError, ValueError, KeyError, OSError) as e:
            raise RecordingError(f"{path}: truncated or corrupt MCAP file ({type(e).__name__}: {e}); "
                                 f"`moddec demos salvage {path}` recovers its complete chunks") from None
    return McapContents(metadata, messages)


def iter_salvageable(fh: IO[bytes]) -> Iterator:
    """Records of a possibly truncated file, in order (chunks unpacked, CRCs checked), until the
    first incomplete or corrupt one."""
    try:
        for record in StreamReader(fh, validate_crcs=True, record_size_limit=64 * 1024 * 1024).records:
            yield record
    except (McapError, EOFError, ValueError, OSError, struct.error):
        return


def salvage(src: Path, dst: Path | None = None) -> tuple[Path, int]:
    """Rewrite the complete chunks of a truncated file as a valid, indexed MCAP file.

    Returns (the new file, messages recovered). The default destination is the source name with
    ``.partial`` removed (or ``.salvaged.mcap``)."""
    src = Path(src)
    if dst is None:
        name = src.name[: -len(PARTIAL)] if src.name.endswith(PARTIAL) else src.stem + ".salvaged.mcap"
        dst = src.with_name(name)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: list[Metadata] = []
    messages: list[Message] = []

    def take(record) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            messages.append(record)
        elif isinstance(record, Metadata):
            metadata.append(record)

    with open(src, "rb") as fh:
        _check_magic(src, fh)
        for record in iter_salvageable(fh):
            take(record)
    tmp = dst.with_name(dst.name + ".tmp")
    with open(tmp, "wb") as out:
        w = Writer(out, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start(profile="moddec", library="moddec")
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in schemas.items()}
        channel_ids = {cid: w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata))
                       for cid, c in channels.items()}
        for m in metadata:
            w.add_metadata(m.name, dict(m.metadata))
        kept = 0
        for msg in messages:
            if msg.channel_id in channel_ids:
                w.add_message(channel_ids[msg.channel_id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
                kept += 1
        w.finish()
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, dst)
    return dst, kept
