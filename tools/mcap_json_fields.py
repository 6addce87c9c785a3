#!/usr/bin/env python3
"""Reads a mocomp recording with the Python `mcap` reader (`pip install mcap`)
and prints, per JSON channel, one line: the topic, its message count and the
field names its messages carry. Fails if a message has a field its channel's
JSON schema does not declare. Every chunk is decompressed on the way (the
B-scans too), so this also checks that another reader decodes the file.

Usage: mcap_json_fields.py FILE.mcap
"""
import json
import sys

from mcap.reader import make_reader


def main(path):
    counts, fields, images = {}, {}, 0
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding != "json":
                images += channel.topic == "/oct_b_scan"
                continue
            declared = json.loads(schema.data)["properties"]
            msg = json.loads(message.data)
            for k in msg:
                if k not in declared:
                    sys.exit(f"{channel.topic}: field `{k}` not in schema {schema.name}")
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            fields.setdefault(channel.topic, set()).update(msg)
    if images == 0:
        sys.exit("no /oct_b_scan images")
    for topic in sorted(counts):
        print(topic, counts[topic], " ".join(sorted(fields[topic])))


if __name__ == "__main__":
    main(sys.argv[1])
