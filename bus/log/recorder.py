"""MCAP recorder and reader (SPEC §6).

Messages are JSON, channels carry the JSON schema of their pydantic model (schema
encoding `jsonschema`), so Foxglove opens a log as is. The writer caches topic ->
channel, registers a schema on first use, refuses a second message type on one topic,
and finishes the file in `__exit__` (also on an exception, so an interrupted run leaves a
readable file). The file is the one `mcap.writer.Writer` writes, through the leaner
`bus.log.mcap_writer.ChunkedWriter`; it is read with the library's reader.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Iterator

from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from pydantic import BaseModel, ValidationError

from .mcap_writer import ChunkedWriter
from ..wire.messages import LOG_SCHEMA, READ_SCHEMAS
from ..wire.topics import model_for, schema_name


class RecorderError(RuntimeError):
    pass


class LogSchemaError(ValueError):
    """A log written with other message schemas than these (its run/meta's schema_version),
    or a message that does not match its topic's schema. The message is one line."""


# what a keeping recorder holds at most: about 3 KiB a message in memory, so about 190 MiB
# (a 4-vehicle run of 5 minutes on a delayed network; a sweep's points are shorter)
KEEP_MAX = 60_000


class McapRecorder:
    def __init__(self, stream: IO[bytes], keep: bool = False):
        """`keep`: also keep what `write` records, as the log would read back
        (`kept`: LoggedMessage in write order), for a caller that needs the run at once;
        only up to KEEP_MAX messages (a longer run is read back: `kept` is then None)."""
        self._stream = stream
        self.kept: list[LoggedMessage] | None = [] if keep else None
        # small chunks: a writer killed mid-run loses at most the last 64 KiB
        self._writer = ChunkedWriter(stream, chunk_size=64 * 1024)
        self._writer.start(profile="", library="coopcruise")
        self._schemas: dict[type, int] = {}
        self._channels: dict[str, tuple[int, type]] = {}
        self._seq = 0
        self._open = True

    @classmethod
    def to_path(cls, path: str | Path, keep: bool = False) -> "McapRecorder":
        """A new log at `path`, written over what is there (and over its segments)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        drop_segments(p)
        rec = cls(p.open("wb"), keep)
        rec._owns = True
        return rec

    def _channel(self, topic: str, model: type) -> int:
        hit = self._channels.get(topic)
        if hit is not None:
            if hit[1] is not model:
                raise RecorderError(f"{topic}: already carries {hit[1].__name__}, not {model.__name__}")
            return hit[0]
        sid = self._schemas.get(model)
        if sid is None:
            schema = json.dumps(model.model_json_schema()).encode()
            sid = self._writer.register_schema(name=schema_name(model), encoding="jsonschema", data=schema)
            self._schemas[model] = sid
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._channels[topic] = (cid, model)
        return cid

    def write(self, topic: str, msg: BaseModel, log_time_s: float | None = None) -> None:
        """Record one message; its log time is its header's send time unless given."""
        cid = self._channel(topic, type(msg))
        t = msg.header.t if log_time_s is None else log_time_s
        ns = max(0, int(round(t * 1e9)))
        data = msg.__pydantic_serializer__.to_json(msg)  # model_dump_json()'s bytes, not decoded to str
        self._writer.add_message(cid, log_time=ns, data=data, publish_time=ns, sequence=self._seq)
        self._seq += 1
        if self.kept is not None:
            self._keep(LoggedMessage(topic, ns, msg, ns))

    def write_raw(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None,
                  msg: BaseModel | None = None) -> None:
        """Record a message already serialised as JSON (the Zenoh recorder's path). In real
        time the log time is when the recorder received it and the publish time is the
        header's send time, so their difference is the bus latency. `msg`: what `data`
        decodes to, for `kept` (a recorder that keeps must give it)."""
        if self.kept is not None and msg is None:
            raise ValueError(f"{topic}: a recorder that keeps what it writes needs the message, not only its bytes")
        cid = self._channel(topic, model_for(topic))
        pub = log_time_ns if publish_time_ns is None else publish_time_ns
        self._writer.add_message(cid, log_time=log_time_ns, data=data, publish_time=pub, sequence=self._seq)
        self._seq += 1
        if self.kept is not None:
            self._keep(LoggedMessage(topic, log_time_ns, msg, pub))

    def _keep(self, m: LoggedMessage) -> None:
        if len(self.kept) >= KEEP_MAX:
            self.kept = None  # let it go: a run this long is read back from its log
        else:
            self.kept.append(m)

    def close(self) -> None:
        if self._open:
            self._open = False
            self._writer.finish()
            if getattr(self, "_owns", False):
                self._stream.close()

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class LoggedMessage:
    topic: str
    log_time_ns: int
    msg: BaseModel
    publish_time_ns: int = 0


MAGIC = b"\x89MCAP0\r\n"


def segments(path: str | Path) -> list[Path]:
    """The files of one run's log: `path` itself, then the segments a restarted recorder
    continued it into (`<stem>.seg1.mcap`, `<stem>.seg2.mcap`, ...), in order; only those
    that exist."""
    p = Path(path)
    out = [p] if p.exists() else []
    k = 1
    while (seg := segment(p, k)).exists():
        out.append(seg)
        k += 1
    return out


def read_segments(path: str | Path, read=None) -> list:
    """A log and the segments a restarted recorder continued it into, read as one: in
    log-time order (ties in segment order), a message two segments both hold once (one
    sender per topic, so topic and seq name it). `read(file, last)` reads one file (default:
    `read_log`, a torn end kept quietly: an earlier segment ends torn by design, its
    recorder was killed); `last` says whether it is the newest."""
    files = segments(path) or [path]
    read = read or (lambda f, last: read_log(f, on_truncated=lambda detail: None))
    msgs: list = []
    for k, f in enumerate(files):
        msgs.extend(read(f, k == len(files) - 1))
    if len(files) == 1:
        return msgs
    seen: set[tuple[str, int]] = set()
    out = []
    for m in sorted(msgs, key=lambda m: m.log_time_ns):
        key = (m.topic, m.msg.header.seq)
        if key not in seen:
            seen.add(key)
            out.append(m)
    return out


def log_topics(path: str | Path) -> set[str] | None:
    """The topics a complete log's summary lists (without reading its messages); None for
    a file without one (a torn log: its writer was killed) or that is not MCAP at all."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - not a readable MCAP file: the caller reads it the long way
        return None
    return None if summary is None else {c.topic for c in summary.channels.values()}


def drop_segments(path: str | Path) -> None:
    """Remove the segments a restarted recorder continued the log at `path` into (not the
    file itself): a new log written there would be read with them as one run."""
    for seg in segments(path):
        if seg != Path(path):
            seg.unlink(missing_ok=True)


def segment(path: str | Path, k: int) -> Path:
    """Segment k of the log `path` (0: the file itself)."""
    p = Path(path)
    return p if k == 0 else p.with_name(f"{p.stem}.seg{k}{p.suffix}")


def read_log(source: str | Path | IO[bytes], topics: list[str] | None = None,
             on_truncated=None) -> Iterator[LoggedMessage]:
    """Every message of a log, parsed back into its model, in log-time order.

    A file whose writer was killed (no summary, a torn last record) is read record by
    record instead: every complete message is kept, and `on_truncated(detail)` hears
    where it ends (without one, the error stands)."""
    stream = open(source, "rb") if isinstance(source, (str, Path)) else source
    try:
        start = stream.tell()
        try:
            got = _in_log_time_order(make_reader(stream), topics)
        except Exception:  # noqa: BLE001 - is it a torn MCAP file, or not one at all?
            stream.seek(start)
            if on_truncated is None or stream.read(len(MAGIC)) != MAGIC:
                raise
            stream.seek(start)
            got = _salvage(stream, topics, on_truncated)
        for topic, message in got:
            yield LoggedMessage(topic, message.log_time, _parse(topic, message.data), message.publish_time)
    finally:
        if isinstance(source, (str, Path)):
            stream.close()


def _in_log_time_order(reader, topics) -> list:
    """(topic, record) of the messages in the reader's log-time order: by log time, ties in
    file order. Read in file order and sorted stably where the chunks are in file order
    (every log this recorder writes), which is that same order without the reader's
    per-message heap."""
    summary = reader.get_summary()
    offsets = [c.chunk_start_offset for c in summary.chunk_indexes] if summary is not None else []
    in_order = bool(offsets) and all(a < b for a, b in zip(offsets, offsets[1:]))
    got = [(channel.topic, message) for _s, channel, message in
           reader.iter_messages(topics=topics, log_time_order=not in_order)]
    if in_order:
        got.sort(key=lambda tm: tm[1].log_time)
    return got


def _parse(topic: str, data: bytes) -> BaseModel:
    try:
        model = model_for(topic)
    except KeyError:
        raise LogSchemaError(f"{topic}: not a coopcruise topic (not a coopcruise run log)") from None
    if topic.endswith("/run/meta"):  # its version first: a newer log may not even parse
        try:
            version = json.loads(data).get("schema_version", 1)
        except (ValueError, AttributeError):
            version = None
        if version not in READ_SCHEMAS:
            raise LogSchemaError(f"run/meta.schema_version: {version!r}: this coopcruise reads logs of "
                                 f"schema version {', '.join(map(str, READ_SCHEMAS))} (written by coopcruise "
                                 f"{_written_by(data)})")
    try:
        return model.model_validate_json(data)
    except ValidationError as exn:
        e = exn.errors()[0]
        where = ".".join(str(p) for p in e["loc"]) or "(message)"
        raise LogSchemaError(f"{topic}: {where}: {e['msg']} (not a {schema_name(model)} of schema version "
                             f"{LOG_SCHEMA})") from None


def _written_by(meta_json: bytes) -> str:
    try:
        return str(json.loads(meta_json).get("version", "unknown"))
    except (ValueError, AttributeError):
        return "unknown"


def _salvage(stream: IO[bytes], topics, on_truncated) -> list:
    """The complete messages of a file read front to back, in log-time order."""
    from mcap.records import Channel, DataEnd, Footer, Message

    channels: dict[int, str] = {}
    got = []
    complete = False
    try:
        for record in StreamReader(stream, record_size_limit=1 << 30).records:
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id in channels:
                topic = channels[record.channel_id]
                if topics is None or topic in topics:
                    got.append((topic, record))
            elif isinstance(record, (DataEnd, Footer)):
                complete = True
    except Exception as exn:  # noqa: BLE001 - the torn end
        on_truncated(f"truncated after {len(got)} complete messages ({type(exn).__name__})")
    else:
        if not complete:
            on_truncated(f"truncated after {len(got)} complete messages (no summary: its writer did not finish)")
    got.sort(key=lambda tm: tm[1].log_time)
    return got


def merge(msgs: list, out: str | Path) -> int:
    """Write a run's messages (`read_segments`' LoggedMessage: every segment's, each once)
    to one complete MCAP file, so that a tool that takes one file (the mcap library's
    seeking reader, Foxglove) has the whole run. Each message keeps its log and publish
    times; its bytes are its model's JSON, which is what the nodes send. Returns the number
    of messages written."""
    n = _write_complete(out, ((m.topic, m.msg.__pydantic_serializer__.to_json(m.msg), m.log_time_ns,
                               m.publish_time_ns) for m in msgs))
    drop_segments(out)
    return n


def finish_torn(path: str | Path) -> int | None:
    """Rewrite a torn log file (its writer was killed: no summary, no footer) as a complete
    one holding the messages it held, byte for byte with their times, nothing more. None
    for a file that is complete already; otherwise the number of messages it holds."""
    if log_topics(path) is not None:
        return None
    with Path(path).open("rb") as f:
        got = _salvage(f, None, lambda detail: None)
    return _write_complete(path, ((topic, r.data, r.log_time, r.publish_time) for topic, r in got))


def _write_complete(out: str | Path, messages) -> int:
    """Write (topic, bytes, log time, publish time) to a complete MCAP file at `out`:
    written aside and moved into place whole, so no reader ever sees half of it."""
    out = Path(out)
    part = out.with_name(f".{out.name}.part")
    n = 0
    with McapRecorder.to_path(part) as rec:
        for topic, data, log_time_ns, publish_time_ns in messages:
            rec.write_raw(topic, data, log_time_ns, publish_time_ns)
            n += 1
    os.replace(part, out)
    return n
