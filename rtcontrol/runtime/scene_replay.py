"""`replay LOG --scene OUT.mcap`: a copy of a log with the Foxglove scene channels added.

For logs written before the scene existed (log version 1) or with `scene_hz = 0`. Every record of
the input (schemas, channels, messages, metadata, attachments) is copied as it is; scene channels
already in the input are replaced. The scene is computed by the same `SceneSource` the writer
uses, from the records `replay.read_log` decodes, with the robot model from the log's own
`config` metadata, each scene message stamped with the log_time of its cycle's /cycle message.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtcontrol.runtime import log_schema as ls
from rtcontrol.runtime import scene_channels as sc


class SceneError(RuntimeError):
    """The log cannot be given a scene (no robot model in it, unreadable)."""


@dataclass
class SceneReport:
    out: Path
    copied: int          # messages copied from the input
    scene: int           # messages added
    cut_short: bool      # the input ended inside a record (a killed run): copied up to there


def add_scene(src: str | Path, out: str | Path, hz: float = sc.DEFAULT_HZ) -> SceneReport:
    from mcap.exceptions import McapError
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    from rtcontrol.runtime.replay import LogError, read_log

    src, out = Path(src), Path(out)
    if src.resolve() == out.resolve():
        raise SceneError("replay --scene: the output must be another file than the log")
    try:
        log = read_log(src)
    except LogError as exc:
        raise SceneError(str(exc)) from None
    params = sc.robot_from_metadata(log.metadata)
    if params is None:
        raise SceneError(f"{src}: no robot.toml in the log's config metadata, cannot draw the robot")
    skip = set(sc.iter_topics())
    log_time_of: dict[int, int] = {}     # t_ns (publish_time) of a /cycle message -> its log_time
    copied = 0
    cut = False
    with open(src, "rb") as fin, open(out, "wb") as fout:
        w = Writer(fout, compression=CompressionType.ZSTD)
        w.start(profile="", library="rtcontrol replay --scene")
        schema_map: dict[int, int] = {}
        chan_map: dict[int, int] = {}
        cycle_chan: set[int] = set()
        try:
            for rec in StreamReader(fin, skip_magic=False).records:
                # (the summary section repeats schemas and channels: each is copied once)
                if isinstance(rec, Schema):
                    if rec.id not in schema_map:
                        schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if (rec.id in chan_map or rec.topic in skip
                            or rec.schema_id not in schema_map and rec.schema_id != 0):
                        continue
                    chan_map[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                          schema_map.get(rec.schema_id, 0),
                                                          dict(rec.metadata))
                    if rec.topic == "/cycle":
                        cycle_chan.add(rec.id)
                elif isinstance(rec, Message):
                    cid = chan_map.get(rec.channel_id)
                    if cid is None:
                        continue
                    w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    copied += 1
                    if rec.channel_id in cycle_chan:
                        log_time_of[rec.publish_time] = rec.log_time
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Attachment):
                    w.add_attachment(rec.log_time, rec.create_time, rec.name, rec.media_type, rec.data)
        except (McapError, EOFError, ValueError, OSError):
            cut = True           # a file cut short: everything before the broken record is kept
        source = sc.SceneSource(params, hz)
        ids: dict[str, int] = {}
        for topic, (name, enc, data) in sc.schemas().items():
            ids[topic] = w.register_channel(topic, "protobuf", w.register_schema(name, enc, data))
        status_schema = w.register_schema("rtcontrol.Status", "jsonschema", ls.STATUS_SCHEMA.encode())
        ids[ls.STATUS_TOPIC] = w.register_channel(ls.STATUS_TOPIC, "json", status_schema)
        recs = log.records
        t_ns = recs["t_ns"].astype(np.int64)
        lts = np.array([log_time_of.get(int(t), int(wall)) for t, wall in
                        zip(t_ns.tolist(), recs["wall_ns"].tolist(), strict=True)], dtype=np.int64)
        added = 0
        step = 4096
        for lo in range(0, len(recs), step):
            batch = recs[lo:lo + step]
            for m in source.messages(batch, lts[lo:lo + step]):
                row = batch[m.index]
                w.add_message(ids[m.topic], int(lts[lo + m.index]), m.data, int(row["t_ns"]),
                              int(row["cycle"]) & 0xFFFFFFFF)
                added += 1
        w.finish()
    return SceneReport(out, copied, added, cut)
