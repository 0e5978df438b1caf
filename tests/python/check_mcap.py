"""Reads a rehearsal's MCAP recording with the `mcap` library and checks it.

Every channel has the expected encoding and schema, and every message decodes: CBOR
envelopes on /wire/* (with the envelope keys of docs/protocol.md), JSON with the
Foxglove well-known schema fields elsewhere. Prints a JSON summary.

With --cut-short, FILE is a recording whose writer was killed (no summary, maybe a
last chunk left open): it is read linearly with the library's NonSeekingReader (the
seeking reader needs the footer) up to where it stops, and the summary says how it
stopped ("stopped": the exception's name, or null at a clean end).

usage: check_mcap.py FILE [--cut-short]
"""
import json
import sys

import cbor2
from mcap.reader import NonSeekingReader, make_reader

ENVELOPE_KEYS = {"v", "id", "seq", "sender", "t", "prio", "life", "kind", "body", "tag"}
REQUIRED = {
    "foxglove.PoseInFrame": {"timestamp", "frame_id", "pose"},
    "foxglove.Log": {"timestamp", "level", "message", "name"},
    "foxglove.CompressedImage": {"timestamp", "frame_id", "data", "format"},
    "foxglove.Grid": {"timestamp", "frame_id", "pose", "column_count", "cell_size", "row_stride", "cell_stride", "fields", "data"},
    "rgd.LinkStatus": {"mission_t", "uplink", "downlink"},
    "rgd.Operation": {"mission_t", "op", "operator", "site", "request", "seq", "description", "detail"},
}


def cut_short(path):
    counts = {}
    operations = []
    stopped = None
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if schema is not None and schema.name == "rgd.Operation":
                    msg = json.loads(message.data)
                    operations.append([msg["op"], msg["operator"], msg["request"], msg["site"]])
        except Exception as e:  # noqa: BLE001 - the point is to report how it stopped
            stopped = type(e).__name__
    print(json.dumps({"counts": counts, "operations": operations, "stopped": stopped}))


def main():
    if len(sys.argv) > 2 and sys.argv[2] == "--cut-short":
        cut_short(sys.argv[1])
        return
    counts = {}
    kinds = {}
    commands = {}
    operations = []
    with open(sys.argv[1], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = {s.id: s for s in summary.schemas.values()}
        for schema, channel, message in reader.iter_messages():
            topic = channel.topic
            counts[topic] = counts.get(topic, 0) + 1
            if channel.message_encoding == "cbor":
                env = cbor2.loads(message.data)
                # `hop` (the hop tag) is on every bundle offered to the link.
                assert set(env) - {"hop"} == ENVELOPE_KEYS, (topic, set(env))
                body = cbor2.loads(env["body"])
                kinds[env["kind"]] = kinds.get(env["kind"], 0) + 1
                if env["kind"] == "command" and isinstance(body, dict):
                    commands[body.get("type")] = commands.get(body.get("type"), 0) + 1
            elif channel.message_encoding == "json":
                assert schema is not None and schema.encoding == "jsonschema", topic
                json.loads(schema.data)
                msg = json.loads(message.data)
                missing = REQUIRED[schema.name] - set(msg)
                assert not missing, (topic, missing)
                if schema.name == "rgd.Operation":
                    operations.append([msg["op"], msg["operator"], msg["request"], msg["site"]])
            else:
                raise AssertionError(f"unexpected encoding {channel.message_encoding} on {topic}")
    print(json.dumps({
        "channels": {t: {"encoding": c.message_encoding, "schema": schemas[c.schema_id].name if c.schema_id else None}
                     for t, c in channels.items()},
        "counts": counts,
        "envelope_kinds": kinds,
        "command_types": commands,
        "operations": operations,
    }))


if __name__ == "__main__":
    main()
