"""``gazeloop record recover FILE -o FIXED.mcap``: a finished copy of an unfinished recording.

A recording whose processes were all killed (SIGKILL, power loss) ends after its last whole
chunk: no summary section, no index, perhaps half a record.  Readers that seek (Foxglove,
``rosbags``, ``gazeloop replay``) refuse it.  This reads it front to back with ``mcap``'s
stream reader, keeps every schema, channel, message, attachment and metadata record up to the
first damaged byte, and writes them to a new, indexed file.  A writer finishes a chunk at
least every 50 ms of recorded time, so what is lost is at most that and the loop's last
unsent cycles (docs/recording.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from drivers.errors import ConfigurationError


def recover(source: Path, target: Path) -> dict[str, Any]:
    """Copy what ``source`` holds intact into ``target``; what was kept and where it stopped."""
    if source.resolve() == target.resolve():
        raise ConfigurationError(f"{target}: recover writes a new file; name another one")
    try:
        src = open(source, "rb")  # noqa: SIM115 - closed below
    except OSError as err:
        raise ConfigurationError(f"{source}: cannot read it: {err.strerror}") from None
    kept = {"messages": 0, "channels": 0, "attachments": 0, "metadata": 0}
    stopped = None
    last_time = 0
    try:
        out = open(target, "wb")  # noqa: SIM115 - closed below
    except OSError as err:
        src.close()
        raise ConfigurationError(f"{target}: cannot write it: {err.strerror}") from None
    with src, out:
        writer = Writer(out, compression=CompressionType.LZ4)
        writer.start(profile="ros2")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        try:
            for record in StreamReader(src).records:
                if isinstance(record, Schema):
                    if record.id not in schemas:
                        schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    if record.id not in channels and record.schema_id in schemas:
                        channels[record.id] = writer.register_channel(
                            record.topic, record.message_encoding, schemas[record.schema_id], record.metadata
                        )
                        kept["channels"] += 1
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(
                        channels[record.channel_id],
                        record.log_time,
                        record.data,
                        record.publish_time,
                        record.sequence,
                    )
                    kept["messages"] += 1
                    last_time = max(last_time, record.log_time)
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time, record.log_time, record.name, record.media_type, record.data
                    )
                    kept["attachments"] += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
                    kept["metadata"] += 1
        except (McapError, EOFError, ValueError, OSError) as err:  # the damaged end: stop there
            stopped = f"{type(err).__name__}: {err}"
        writer.finish()
    if not kept["channels"]:
        target.unlink()
        raise ConfigurationError(f"{source}: no MCAP records to recover ({stopped or 'empty'})")
    return {**kept, "last_log_time_s": last_time * 1e-9, "stopped_at": stopped}
