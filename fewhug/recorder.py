"""``fewhug record``: all of a run's bus traffic to rotating MCAP files.

The Zenoh callback only appends (key, bytes, time) to a bounded ring; a writer
thread drains it, so a slow disk never slows a publisher (a full ring drops the
oldest message and counts it). Messages keep their msgpack payload as is
(message encoding ``msgpack``), one channel per stream (``KeySpace.stream``: the actor, question or
version is in the payload, so channels stay few however long the run); what people look at is also
written as JSON with a JSON Schema on ``<stream>/view`` (``fewhug.views``). Files are chunked,
zstd-compressed and indexed (a reader seeks by time); the chunk in progress is closed every second,
so a crash loses at most a second. Trajectories and answers come through reliable subscribers: a
restarted recorder catches up what the publishers still cache and writes each payload once (what no
one still had is counted in ``fewhug_recorder_unrecovered_total``; not counted: a sample in flight while
the subscription is set up that a later one overtakes, since Zenoh's advanced subscriber starts a
publisher's stream at the first sample it sees); one that does not belong on its key (another type, or
not its sender's key: ``KeySpace.wrong_sender``) is counted as the Bus counts it and not recorded. Files rotate
by size; policy weights, the one big message, are decimated (``bus.record_weights_every_s``; skipped ones are
counted); on start, footer-less files left by a crash are recovered by re-writing every complete
record into a valid file.
"""

from __future__ import annotations

import collections
import hashlib
import io
import json
import logging
import os
import shutil
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from fewhug.bus.codec import CodecError, decode
from fewhug.bus.metrics import BUS_MALFORMED, RECORDED, RECORDED_BYTES, RECORDER_DISK_FREE, RECORDER_WRITE_ERRORS
from fewhug.bus.metrics import RECORDER_LOST as LOST
from fewhug.bus.metrics import RECORDER_SKIPPED_WEIGHTS as SKIPPED_WEIGHTS
from fewhug.bus.metrics import RECORDER_UNRECOVERED as UNRECOVERED
from fewhug.bus.session import Bus
from fewhug.config import TrainConfig
from fewhug.node import EXIT_FATAL, Node
from fewhug.views import SCHEMAS, VIEW_SUFFIX, VIEWED, view_of

log = logging.getLogger("fewhug.recorder")
# A chunk is compressed and indexed as one. It is closed every FLUSH_S (the size is only a ceiling), so a
# chunk is what reached the disk at one flush: after a failed write its messages are written again, once.
CHUNK_BYTES = 64 << 20
FLUSH_S = 1.0


def recover(path: Path) -> Path | None:
    """Rewrite the complete records of a crashed (footer-less) file; returns the new file or None."""
    out = path.with_suffix(".recovered.mcap")
    count, damage = 0, FileDamage()
    with open(path, "rb") as f, open(out, "wb") as g:
        writer = Writer(g, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        writer.start(profile="fewhug", library="fewhug-recorder")
        schemas: dict[int, int] = {0: 0}
        channels: dict[int, int] = {}
        for record in read_mcap(f, damage):
            if isinstance(record, Schema) and record.id not in schemas:
                schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel) and record.id not in channels:
                channels[record.id] = writer.register_channel(record.topic, record.message_encoding,
                                                              schemas.get(record.schema_id, 0))
            elif isinstance(record, Message) and record.channel_id in channels:
                writer.add_message(channels[record.channel_id], record.log_time, record.data, record.publish_time)
                count += 1
        # what could not be recovered stays known to whoever reads the recovered file (read_mcap)
        writer.add_metadata(RECOVERED, {"from": path.name, "cut_short": str(damage.cut_short).lower(),
                                        "damaged_chunks": str(damage.damaged_chunks)})
        writer.finish()
    log.info("recovered %d messages from %s (%d damaged chunks skipped%s)", count, path, damage.damaged_chunks,
             ", its end torn" if damage.cut_short else "")
    path.rename(path.with_suffix(".crashed"))
    return out


MAGIC = b"\x89MCAP0\r\n"
RECOVERED = "fewhug.recovered"
"""The metadata record ``recover`` leaves in a recovered file: its source, and what could not be recovered."""


def is_complete(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(0, 2)
        if f.tell() < 8:
            return False
        f.seek(-8, 2)
        return f.read(8) == MAGIC


@dataclass
class FileDamage:
    """What one MCAP file could not give back to ``read_mcap``."""

    damaged_chunks: int = 0
    """Chunks whose checksum or decompression failed: skipped, the chunks after them read."""
    cut_short: bool = False
    """Reading stopped before the end of its bytes (cut, torn by a crash, or a record whose frame is damaged):
    what followed is unknown. A file that ends on a record boundary without its footer (a recorder still
    writing it, or killed between two flushes) is not cut short."""
    unread: dict[int, int] = field(default_factory=dict)
    """Channel id -> messages a finished file's statistics count that none of its readable chunks held."""


def read_mcap(f, damage: FileDamage):
    """Every readable schema, channel and message of an MCAP file, finished or not; what it could not read goes
    in ``damage``. A finished file's chunks are read one by one from its index, so a damaged chunk is skipped
    and the others read, and its statistics say how many messages the damage took. Any other file (no footer:
    a crash, a live recorder, a cut) is read from its start, record by record, to its end or to the first
    record that cannot be framed. A file ``recover`` wrote says what its source lacked (``RECOVERED``)."""
    summary, recovered = _summary(f)
    if summary is None:
        yield from _read_from_start(f, damage)
        return
    if recovered:
        damage.cut_short = recovered.get("cut_short") == "true"
        damage.damaged_chunks += int(recovered.get("damaged_chunks", "0"))
    yield from summary.schemas.values()
    yield from summary.channels.values()
    read: collections.Counter = collections.Counter()
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        f.seek(index.chunk_start_offset)
        try:
            frame = _frame(f)
        except EOFError:
            frame = None
        if frame is None or frame[0] != Opcode.CHUNK:  # the index points at no chunk: its frame is damaged
            damage.damaged_chunks += 1
            continue
        for record in _chunk_records(frame[1], damage) or ():
            if isinstance(record, Message):
                read[record.channel_id] += 1
            yield record
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    damage.unread = {channel: n - read[channel] for channel, n in counts.items() if n > read[channel]}


def _summary(f):
    """A finished file's summary (its index, channels and statistics) and ``RECOVERED`` metadata ({} if none);
    (None, {}) for a file without a footer, or one whose summary is not readable."""
    from mcap.reader import make_reader

    f.seek(0, 2)
    size = f.tell()
    if size < 2 * len(MAGIC):
        return None, {}
    f.seek(size - len(MAGIC))
    if f.read(len(MAGIC)) != MAGIC:
        return None, {}
    try:
        f.seek(0)
        reader = make_reader(f)
        summary = reader.get_summary()
        recovered = next((m.metadata for m in reader.iter_metadata() if m.name == RECOVERED), {})
        return summary, recovered
    except Exception:  # a damaged footer or summary: the file is read from its start instead
        return None, {}


def _read_from_start(f, damage: FileDamage):
    f.seek(0)
    size = os.fstat(f.fileno()).st_size
    if f.read(len(MAGIC)) != MAGIC:
        damage.cut_short = True
        return
    while True:
        try:
            frame = _frame(f)
        except EOFError:  # torn: cut short, unless a recorder is still writing the file (it grew meanwhile)
            damage.cut_short = os.fstat(f.fileno()).st_size == size
            return
        if frame is None or frame[0] == Opcode.FOOTER:
            return
        opcode, body = frame
        try:
            Opcode(opcode)
        except ValueError:  # not a record: a damaged frame, and nothing after it can be found
            damage.cut_short = True
            return
        if opcode == Opcode.CHUNK:
            yield from _chunk_records(body, damage) or ()
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            try:
                stream = ReadDataStream(io.BytesIO(body))
                yield Message.read(stream, len(body)) if opcode == Opcode.MESSAGE else \
                    (Schema if opcode == Opcode.SCHEMA else Channel).read(stream)
            except Exception:  # a damaged record outside any chunk: skipped
                damage.damaged_chunks += 1


def _frame(f) -> tuple[int, bytes] | None:
    """The next record as (opcode, body), read by its own length (MCAP: a 1-byte opcode and an 8-byte length):
    a record damaged inside never shifts the ones after it. None at the end of the file; EOFError if torn."""
    head = f.read(9)
    if not head:
        return None
    if len(head) < 9:
        raise EOFError
    opcode, length = struct.unpack("<BQ", head)
    if length > os.fstat(f.fileno()).st_size - f.tell():  # (a damaged length: never read past the end)
        raise EOFError
    return opcode, f.read(length)


def _chunk_records(body: bytes, damage: FileDamage) -> list | None:
    """The records in a chunk, or None (counted) when its checksum, compression or layout fails."""
    try:
        return breakup_chunk(Chunk.read(ReadDataStream(io.BytesIO(body))), validate_crc=True)
    except Exception:  # zstd, CRC32 or parsing errors alike: the chunk is damaged
        damage.damaged_chunks += 1
        return None


class RecentDigests:
    """Digests of the last ``capacity`` reliable payloads, for the recorder's write-once check.

    A resend can only repeat what a publisher still caches (its last 10,000 samples), so a window of
    many publishers' caches catches every resend while memory stays bounded on a long run (~100 bytes a
    digest); a resend older than the window would be written twice, never lost."""

    def __init__(self, capacity: int = 200_000):
        self.capacity = capacity
        self._digests: dict[bytes, None] = {}  # insertion order: the oldest first

    def __len__(self) -> int:
        return len(self._digests)

    def __contains__(self, digest: bytes) -> bool:
        return digest in self._digests

    def add(self, digest: bytes) -> bool:
        """Remember ``digest``; False if it was already there (a resend)."""
        if digest in self._digests:
            return False
        self._digests[digest] = None
        if len(self._digests) > self.capacity:
            del self._digests[next(iter(self._digests))]
        return True


class Recorder:
    """``on_error``: what a write error does: ``warn`` (counted in ``fewhug_recorder_write_errors_total``,
    logged, retried every ``retry_s``; messages wait in the ring meanwhile, and those it cannot hold are
    counted as lost) or ``stop`` (``failed`` says why; the caller ends the run)."""

    def __init__(self, bus: Bus, directory: Path, ring_size: int = 100_000, rotate_bytes: int = 256 * 2**20,
                 weights_every_s: float = 0.0, on_error: str = "warn", retry_s: float = 2.0, views: bool = True):
        self.bus, self.dir, self.views = bus, Path(directory), views
        self.weights_every_s = weights_every_s
        self.on_error, self.retry_s = on_error, retry_s
        self.error: str | None = None  # the last write error
        self.failed: str | None = None  # set when on_error is stop
        self.holds_chunks = False  # the file being written has a chunk on disk (else a failed one is removed)
        self._last_logged = -float("inf")
        self._last_weights = -float("inf")
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            for old in sorted(self.dir.glob("*.mcap")):
                if not old.name.endswith(".recovered.mcap") and not is_complete(old):
                    recover(old)
        except OSError as e:  # the write loop counts it and keeps trying (or stops, as configured)
            self._write_failed(e)
        self.ring: collections.deque = collections.deque(maxlen=ring_size)
        self.rotate_bytes = rotate_bytes
        self.stop = threading.Event()
        self._seen = RecentDigests()
        keys = bus.keys  # key prefixes of the reliable streams (without the '*'), once: on_sample is the hot path
        self._reliable_prefixes = (keys.all_trajectories[:-1], keys.all_label_answers[:-1])
        # their recording channels (older recordings: one channel per key, under the same prefix)
        self._reliable_topics = (keys.stream(keys.trajectory("a")), keys.stream(keys.label_answer("a")))
        self._seen_lock = threading.Lock()
        self._refused_keys: set[str] = set()
        self.thread = threading.Thread(target=self._write_loop, daemon=True)


    def _seen_in_files(self) -> RecentDigests:
        """Digests of the trajectories and answers already in this folder (a restarted recorder's; the newest
        files last, so the window keeps the latest)."""
        seen, prefixes = RecentDigests(self._seen.capacity), self._reliable_topics
        for path in sorted(self.dir.glob("*.mcap")):
            reliable: set[int] = set()  # channel ids of the reliable streams
            try:
                with open(path, "rb") as f:  # what a damaged chunk held is recorded again rather than lost
                    for record in read_mcap(f, FileDamage()):
                        if isinstance(record, Channel) and record.message_encoding == "msgpack" \
                                and record.topic.startswith(prefixes):
                            reliable.add(record.id)
                        elif isinstance(record, Message) and record.channel_id in reliable:
                            seen.add(hashlib.blake2b(record.data, digest_size=16).digest())
            except OSError as e:  # an unreadable old file: recorded again rather than lost
                log.warning("could not read %s for catch-up: %s", path, e)
        return seen

    def on_reliable(self, key: str, data: bytes) -> None:
        """Trajectories and answers: also replayed from the publishers' caches after a restart of the
        recorder, so each payload is written once (a resend has the same bytes)."""
        digest = hashlib.blake2b(data, digest_size=16).digest()
        with self._seen_lock:
            if not self._seen.add(digest):
                return
        self._append(key, data)

    def _refused(self, key: str, msg) -> bool:
        """A trajectory or answer that a consumer's Bus would drop for its key (of another type, or not its
        sender's key: ``KeySpace.wrong_type``, ``wrong_sender``) is counted and not recorded, as the consumers drop
        it: a learner resumed from the recording, or ``fewhug replay``, would otherwise take it in (the recording's
        channels do not keep the key it came on), and a squatted (sender, seq) there would silence the real
        sender's."""
        refused = self.bus.keys.wrong_type(key, msg) or self.bus.keys.wrong_sender(key, msg)
        if refused is None:
            return False
        BUS_MALFORMED.labels(refused.reason).inc()
        if key not in self._refused_keys:  # once per key, so a broken sender cannot flood the log
            self._refused_keys.add(key)
            log.warning("not recording a message on %s: %s", key, refused)
        return True

    def on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        if key.startswith(self._reliable_prefixes):
            return  # taken by the reliable subscribers
        if key == self.bus.keys.policy and self.weights_every_s > 0:
            now = time.monotonic()
            if now - self._last_weights < self.weights_every_s:
                SKIPPED_WEIGHTS.inc()
                return
            self._last_weights = now
        self._append(key, sample.payload.to_bytes())

    def _append(self, key: str, data: bytes) -> None:
        if len(self.ring) == self.ring.maxlen:
            LOST.inc()
        self.ring.append((key, data, time.time_ns()))

    def start(self) -> None:
        self._seen = self._seen_in_files()
        # The reliable streams first: a publisher that sees any subscriber of the recorder's sees them.
        for key in (self.bus.keys.all_trajectories, self.bus.keys.all_label_answers):
            self.bus.subscribe_raw(key, self.on_reliable, reliable=True, on_miss=UNRECOVERED.inc)
        self.subscriber = self.bus.session.declare_subscriber(self.bus.keys.everything, self.on_sample)
        self.thread.start()

    def _open(self):
        path = self.dir / f"fewhug-{time.strftime('%Y%m%d-%H%M%S')}-{time.time_ns() % 10**6:06d}.mcap"
        f = open(path, "wb")
        self.holds_chunks = False  # nothing of this file is on disk yet
        try:  # chunked, zstd-compressed and indexed: a viewer seeks by time without reading the file
            writer = Writer(f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
            writer.start(profile="fewhug", library="fewhug-recorder")
        except OSError:
            _abandon(f, discard=True)
            raise
        return f, writer, {}

    def _write_failed(self, e: OSError) -> None:
        RECORDER_WRITE_ERRORS.inc()
        self.error = f"{e.strerror or e} in {self.dir}"
        if time.monotonic() - self._last_logged > 30.0:  # once per 30 s, not per message
            log.error("recording: write failed (%s); %s", self.error,
                      "stopping the run (bus.record_errors stop)" if self.on_error == "stop" else
                      f"retrying every {self.retry_s:g} s, messages wait in the ring")
            self._last_logged = time.monotonic()
        if self.on_error == "stop":
            self.failed = self.error

    def _write_loop(self) -> None:
        f: Any = None  # the open file and its writer, or None (before the first, or after a write failed)
        writer: Any = None
        channels: dict = {}
        unflushed: list = []  # written into the chunk in progress: on disk only once flush() returns
        last_flush = last_free = 0.0
        while (not self.stop.is_set() or self.ring or unflushed) and self.failed is None:
            try:
                if writer is None:
                    f, writer, channels = self._open()
                while self.ring:
                    self._write_one(writer, channels, unflushed, self.ring.popleft())
                if unflushed and (time.monotonic() - last_flush >= FLUSH_S or self.stop.is_set()):
                    self._flush(writer, unflushed)
                    last_flush = time.monotonic()
                    if f.tell() > self.rotate_bytes:
                        f, writer, channels = self._rotate(f, writer)
                self.error = None
            except OSError as e:
                self._write_failed(e)
                # its complete chunks are recovered into a valid file on the next start; a file that got none holds
                # nothing to recover (each retry on a full disk would otherwise leave one more empty file)
                _abandon(f, discard=not self.holds_chunks)
                f = writer = None
                if not self._requeue(unflushed):
                    break
                continue
            if time.monotonic() - last_free >= 5.0:
                _export_disk_free(self.dir)
                last_free = time.monotonic()
            time.sleep(0.01)
        try:
            if writer is not None:
                writer.finish()
                f.close()
        except OSError as e:
            self._write_failed(e)
            _abandon(f, discard=not self.holds_chunks)

    def _write_one(self, writer: Writer, channels: dict, unflushed: list, item: tuple[str, bytes, int]) -> None:
        """Write one message of the ring into the chunk in progress (and its JSON view, where it has one); a
        refused one is dropped (``_refused``)."""
        key, data, t = item
        reliable = key.startswith(self._reliable_prefixes)
        # decoded only on the reliable streams and those that have a view (never weights or snapshots)
        viewed = self.views and self.bus.keys.message_type(key) in VIEWED
        msg = _decoded(data) if reliable or viewed else None
        if reliable and msg is not None and self._refused(key, msg):
            return
        unflushed.append(item)
        topic = self.bus.keys.stream(key)
        if topic not in channels:
            channels[topic] = writer.register_channel(topic, "msgpack", 0)
        writer.add_message(channels[topic], t, data, t)
        view = _view(msg) if viewed and msg is not None else None
        if view is not None:  # the same message as JSON with a schema, for a person's viewer
            name, body = view
            vtopic = topic + VIEW_SUFFIX
            if vtopic not in channels:
                schema = writer.register_schema(SCHEMAS[name]["title"], "jsonschema",
                                                json.dumps(SCHEMAS[name]).encode())
                channels[vtopic] = writer.register_channel(vtopic, "json", schema)
            writer.add_message(channels[vtopic], t, body, t)

    def _flush(self, writer: Writer, unflushed: list) -> None:
        writer.flush()  # closes the chunk: at most FLUSH_S of messages are lost to a crash
        self.holds_chunks = True
        RECORDED.inc(len(unflushed))
        RECORDED_BYTES.inc(sum(len(d) for _, d, _ in unflushed))
        unflushed.clear()

    def _rotate(self, f, writer: Writer):
        """Finish the file (footer and index) and open the next one."""
        writer.finish()
        f.close()
        return self._open()

    def _requeue(self, unflushed: list) -> bool:
        """After a failed write: the chunk that failed is torn on disk, so its messages go back first, to the next
        file. False when closing (what is left is lost, and counted): the write loop ends."""
        overflow = len(self.ring) + len(unflushed) - (self.ring.maxlen or 0)
        if self.ring.maxlen and overflow > 0:
            LOST.inc(overflow)  # the ring keeps the oldest here; what does not fit is counted
        self.ring.extendleft(reversed(unflushed))
        unflushed.clear()
        if self.stop.is_set():  # closing and still cannot write
            LOST.inc(len(self.ring))
            self.ring.clear()
            return False
        if self.failed is None:
            self.stop.wait(self.retry_s)
        return True

    def close(self) -> None:
        """Stop taking messages first, then drain the ring and finish the file (footer and index)."""
        self.subscriber.undeclare()
        self.stop.set()
        self.thread.join()


def _decoded(data: bytes):
    """The message in a payload, or None: not a message at all (junk on the bus is recorded as it came)."""
    try:
        return decode(data)
    except (CodecError, ValueError, TypeError, IndexError, AttributeError):
        return None


def _view(msg):
    """The JSON view of a recorded message (``fewhug.views``), or None: not one people look at."""
    try:
        return view_of(msg)
    except (ValueError, TypeError, IndexError, AttributeError):
        return None


def _export_disk_free(directory: Path) -> None:
    try:
        RECORDER_DISK_FREE.set(shutil.disk_usage(directory).free)
    except OSError:
        pass


def _abandon(f, discard: bool = False) -> None:
    """Close a file whose writes failed, ignoring that closing fails too (its buffer cannot be written); with
    ``discard``, remove it (it holds no complete chunk)."""
    if f is None:
        return
    try:
        f.close()
    except OSError:
        pass
    if discard:
        Path(f.name).unlink(missing_ok=True)


class RecorderNode(Node):
    """The recorder's process: a ``Recorder`` on the node's bus session, until stopped or, with
    ``bus.record_errors stop``, until a write fails."""

    role = "recorder"

    def __init__(self, cfg: TrainConfig, directory: Path | None = None, stop_event: threading.Event | None = None):
        super().__init__(cfg, "recorder", stop_event=stop_event)
        self.recorder = Recorder(self.bus, Path(directory or Path(cfg.out) / "mcap"),
                                 weights_every_s=cfg.bus.record_weights_every_s, on_error=cfg.bus.record_errors,
                                 views=cfg.bus.record_views)
        self.recorder.start()  # subscribed before the node is announced

    def tick(self) -> bool | None:
        if self.recorder.failed is not None:
            return False
        self.stop_event.wait(0.5)
        return None

    def finish(self) -> int:
        """Drain the ring and finish the file; 0, or ``EXIT_FATAL`` after a write error that stops the run."""
        self.recorder.close()
        if self.recorder.failed is not None:
            print(f"[recorder] stopping the run: the recording failed ({self.recorder.failed}); bus.record_errors "
                  "is stop", flush=True)
            return EXIT_FATAL
        return 0


def run_recorder(cfg, directory: Path | None = None, stop_event: threading.Event | None = None) -> int:
    """The recorder role: record the run's bus to ``directory`` (default OUT/mcap) until stopped. Returns 0,
    or ``EXIT_FATAL`` after a write error with ``bus.record_errors stop``."""
    return RecorderNode(cfg, directory, stop_event).run()
