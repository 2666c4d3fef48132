#!/usr/bin/env python3
"""Checks that what a camera process sent is what tofu received and recorded:
every frame of the publisher's manifest (tools/camera_publisher.py) is in the
MCAP recording once, with its trigger, its exposure stamp and its exact
pixels, and nothing else is; with a `tofu live --summary` JSON, every camera's
received and recorded counts equal its sent frames and none was refused.

    python tools/check_sent_recorded.py sent.jsonl session.mcap --summary live.json
"""
import argparse
import collections
import hashlib
import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("manifest")
    parser.add_argument("recording")
    parser.add_argument("--summary", help="tofu live's JSON summary")
    args = parser.parse_args()

    sent = collections.defaultdict(dict)
    with open(args.manifest) as f:
        for line in f:
            frame = json.loads(line)
            sent[frame["camera"]][frame["trigger"]] = (frame["exposure_ns"], frame["sha256"])

    recorded = collections.defaultdict(dict)
    problems = []
    with open(args.recording, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, image in reader.iter_decoded_messages():
            if not channel.topic.endswith("/image"):
                continue
            camera = channel.topic.split("/")[1]
            if image.step != image.width * 3 or image.encoding != "rgb8":
                problems.append(f"{camera}: recorded as {image.encoding} with step {image.step}")
            digest = hashlib.sha256(bytes(image.data)).hexdigest()
            if message.sequence in recorded[camera]:
                problems.append(f"{camera}: trigger {message.sequence} recorded twice")
            recorded[camera][message.sequence] = (message.log_time, digest)

    for camera in sorted(set(sent) | set(recorded)):
        mine, theirs = sent.get(camera, {}), recorded.get(camera, {})
        lost = sorted(set(mine) - set(theirs))
        extra = sorted(set(theirs) - set(mine))
        changed = sorted(t for t in set(mine) & set(theirs) if mine[t] != theirs[t])
        for what, triggers in (("not recorded", lost), ("recorded, never sent", extra), ("differ", changed)):
            if triggers:
                problems.append(f"{camera}: {len(triggers)} frames {what} (first trigger {triggers[0]})")
        print(f"{camera}: {len(mine)} sent, {len(theirs)} recorded, {len(mine) - len(lost) - len(changed)} identical")

    if args.summary:
        with open(args.summary) as f:
            summary = json.load(f)
        for camera in summary["cameras"]:
            name, count = camera["name"], len(sent.get(camera["name"], {}))
            for field in ("frames", "recorded"):
                if camera[field] != count:
                    problems.append(f"{name}: summary `{field}` {camera[field]}, sent {count}")
            if camera["rejected"] or camera["receive_errors"] or camera.get("unavailable"):
                problems.append(f"{name}: refused {camera['rejected']}, receive errors {camera['receive_errors']}")

    for problem in problems:
        print(f"error: {problem}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
