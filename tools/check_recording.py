#!/usr/bin/env python3
"""Cross-checks a tofu-rig MCAP recording with the reference Python MCAP
reader and its protobuf decoder: every camera has an image and a calibration
channel, every message decodes, and each frame has its ground truth.

    python tools/check_recording.py recordings/sample-8cam.mcap --cameras 8
"""
import argparse
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording")
    parser.add_argument("--cameras", type=int, required=True, help="expected camera count")
    args = parser.parse_args()

    with open(args.recording, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schema_of = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        counts = {}
        for _, channel, _, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if schema_of[channel.topic] == "foxglove.CameraCalibration":
                assert len(decoded.K) == 9 and decoded.width > 0, f"{channel.topic}: bad calibration"
            if schema_of[channel.topic] == "tofu.FaceGroundTruth":
                assert len(decoded.vertices_f32le) == 12 * decoded.vertex_count, "ground truth size"
        attachments = [a.name for a in reader.iter_attachments()]

    image_topics = sorted(t for t, s in schema_of.items() if s in ("foxglove.CompressedImage", "foxglove.RawImage"))
    problems = []
    if len(image_topics) != args.cameras:
        problems.append(f"{len(image_topics)} image channels, expected {args.cameras}")
    for topic in image_topics:
        calibration = topic.replace("/image", "/calibration")
        if schema_of.get(calibration) != "foxglove.CameraCalibration" or counts.get(calibration, 0) == 0:
            problems.append(f"{topic}: no calibration on {calibration}")
    if "rig.toml" not in attachments:
        problems.append("no rig.toml attachment")
    frames = max((counts.get(t, 0) for t in image_topics), default=0)
    if counts.get("/ground_truth/face", 0) != frames:
        problems.append(f"{counts.get('/ground_truth/face', 0)} ground-truth messages for {frames} frames")
    print(f"{args.recording}: {len(image_topics)} cameras, {frames} frames, topics {counts}")
    for problem in problems:
        print(f"error: {problem}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
