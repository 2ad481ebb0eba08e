"""The flight log's file written by Foxglove's compiled MCAP writer (``foxglove-sdk``), the same interface as
:class:`sr_mav.logs.mcap_records.McapFile` (mcap's pure-Python writer, kept as the reference): the recorder's
default and the feed sink's file (issue 14).

The same format: zstd chunks of 512 KiB, chunk, data-section and summary CRCs, message and chunk indexes,
statistics and summary offsets, schemas and channels repeated in the summary; the raw MAVLink channels have
no schema (schema id 0), as today. What foxglove-sdk does not let a caller set, and so differs from a log of
:class:`~sr_mav.logs.mcap_records.McapFile` (no reader of ours looks at them): the Header's ``library``
(``foxglove-sdk-python/... mcap-rust/...``), each message's ``publish_time`` (its log time, not the wall
clock of the write) and ``sequence`` (the writer's own per-channel count).

The raw channels go through ``Context._create_channel`` with no schema: foxglove-sdk's public ``Channel``
asks for a schema unless the encoding is JSON (0.30.3), and a log with a schema record for its raw frames
would no longer be today's format.
"""

from __future__ import annotations

from pathlib import Path

from sr_mav.errors import UsageError

CHUNK_BYTES = 512 * 1024
"""As :class:`~sr_mav.logs.mcap_records.McapFile`."""
ZSTD_LEVEL = 1
"""zstd's fastest positive level: on a 512-KiB chunk of a flight log 1.26 ms and 125.5 KB, against 1.69 ms
and 134.9 KB at the default level 3 (python-zstandard, 2026-12-20). A chunk's compression holds up the
lockstep tick it falls in; readers do not care about the level."""


def available() -> bool:
    """Whether ``foxglove-sdk`` is installed."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        return False
    return True


class FoxgloveMcapFile:
    """A new MCAP file, never an existing one, written by foxglove-sdk's Rust writer."""

    def __init__(self, path: str | Path):
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            open(self.path, "xb").close()  # claimed atomically: the never-overwrite rule, then ours to write
        except FileExistsError:
            raise UsageError(f"log {self.path} exists; sr-mav never overwrites a log (choose another --log)") from None
        except OSError as exc:
            raise UsageError(f"cannot create log {self.path}: {exc.strerror or exc}") from None
        options = MCAPWriteOptions(
            compression=MCAPCompression.Zstd, profile="", chunk_size=CHUNK_BYTES, use_chunks=True,
            emit_statistics=True, emit_summary_offsets=True, emit_message_indexes=True, emit_chunk_indexes=True,
            repeat_channels=True, repeat_schemas=True, calculate_chunk_crcs=True, calculate_data_section_crc=True,
            calculate_summary_section_crc=True, compression_level=ZSTD_LEVEL,
            compression_threads=0)  # no zstd threads: the loop's cores
        self._schema_type = foxglove.Schema
        self._context = foxglove.Context()
        self._writer = foxglove.open_mcap(self.path, allow_overwrite=True, context=self._context,
                                          writer_options=options)
        self._schemas: dict[int, object] = {}
        self._channels: list = []

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        self._schemas[len(self._schemas) + 1] = self._schema_type(name=name, encoding=encoding, data=data)
        return len(self._schemas)

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        schema = self._schemas[schema_id] if schema_id else None
        channel = self._context._create_channel(topic, message_encoding=message_encoding, schema=schema,
                                                metadata=dict(metadata or {}))
        self._channels.append(channel.log)
        return len(self._channels) - 1

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int = 0,
                    sequence: int = 0) -> None:
        """``publish_time`` and ``sequence`` are the writer's own (see the module's docstring)."""
        self._channels[channel_id](data, log_time)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.write_metadata(name, data)

    def flush(self) -> None:
        """Close the open chunk and push it to disk: what a killed run leaves readable."""
        self._writer.flush()

    def finish(self) -> None:
        self._writer.close()
