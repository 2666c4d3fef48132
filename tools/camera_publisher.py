#!/usr/bin/env python3
"""Reference camera process: publishes a rig's frames to tofu over iceoryx2
shared memory, written only against docs/transport.md and iceoryx2's Python
binding (PyPI `iceoryx2`).

Frames come from an MCAP recording (each camera's `/<camera>/image` topic,
decoded to rgb8 and cycled) and are published at the rig's frame rate, one
trigger counter for all cameras, exposure stamps from CLOCK_REALTIME.

    python tools/camera_publisher.py --rig rig-config/synthetic-8cam.toml \
        --recording recordings/sample-8cam.mcap --triggers 150 \
        --wait-subscribers 1 --manifest sent.jsonl
"""
import argparse
import ctypes
import hashlib
import io
import json
import sys
import time
import tomllib

import iceoryx2 as iox2
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image

# --- The contract (docs/transport.md) ---------------------------------------

PIXEL_FORMAT = {"rgb8": 0, "bgr8": 1, "mono8": 2}
HAS_TRIGGER = 1
MAX_PUBLISHERS = 1
MAX_SUBSCRIBERS = 4
SUBSCRIBER_BUFFER = 8


class FrameHeader(ctypes.Structure):
    """The 40-byte header in front of every frame's pixels."""

    _fields_ = [
        ("pixel_format", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("stride", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("trigger", ctypes.c_uint64),
        ("exposure_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """The versioned type name both sides agree on."""
        return "tofu_rig::FrameHeader.v1"


assert ctypes.sizeof(FrameHeader) == 40 and ctypes.alignment(FrameHeader) == 8


def service_name(rig: str, camera: str) -> str:
    return f"tofu/{rig}/{camera}/frames"


def open_camera_service(node, rig: str, camera: str):
    """Opens or creates a camera's service with exactly tofu's settings."""
    return (
        node.service_builder(iox2.ServiceName.new(service_name(rig, camera)))
        .publish_subscribe(iox2.Slice[ctypes.c_uint8])  # u8, not c_byte (i8)
        .user_header(FrameHeader)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .history_size(0)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        .enable_safe_overflow(True)
        .open_or_create()
    )


# --- This process ------------------------------------------------------------


def recorded_frames(path: str, cameras: list[str]) -> list[list[bytes]]:
    """Per camera (rig order), the recording's images as rgb8 rows."""
    frames: dict[str, list[bytes]] = {c: [] for c in cameras}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = [f"/{c}/image" for c in cameras]
        for _, channel, _, image in reader.iter_decoded_messages(topics=topics):
            camera = channel.topic.split("/")[1]
            if hasattr(image, "format"):  # foxglove.CompressedImage
                rgb = Image.open(io.BytesIO(image.data)).convert("RGB").tobytes()
            else:  # foxglove.RawImage
                rgb = bytes(image.data)
            frames[camera].append(rgb)
    missing = [c for c in cameras if not frames[c]]
    if missing:
        sys.exit(f"{path}: no images for camera(s) {', '.join(missing)}")
    return [frames[c] for c in cameras]


def wait_for_subscribers(services, wanted: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while any(s.dynamic_config.number_of_subscribers < wanted for _, s in services):
        if time.monotonic() > deadline:
            waiting = [n for n, s in services if s.dynamic_config.number_of_subscribers < wanted]
            sys.exit(f"no {wanted} subscriber(s) after {timeout_s} s on: {', '.join(waiting)}")
        time.sleep(0.05)


def publish(publisher, width: int, height: int, trigger: int, exposure_ns: int, rgb: bytes) -> None:
    """Sends one rgb8 frame."""
    sample = publisher.loan_slice_uninit(len(rgb))
    header = sample.user_header().contents
    header.pixel_format = PIXEL_FORMAT["rgb8"]
    header.width, header.height, header.stride = width, height, width * 3
    header.flags, header.reserved = HAS_TRIGGER, 0
    header.trigger = trigger
    header.exposure_ns = exposure_ns
    ctypes.memmove(sample.payload().as_ptr(), rgb, len(rgb))
    sample.assume_init().send()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rig", required=True, help="rig TOML (names, resolutions, fps)")
    parser.add_argument("--recording", required=True, help="MCAP file to take images from")
    parser.add_argument("--triggers", type=int, default=60, help="frame periods to publish")
    parser.add_argument("--wait-subscribers", type=int, default=0, help="subscribers each camera waits for")
    parser.add_argument("--wait-timeout-s", type=float, default=60.0)
    parser.add_argument("--manifest", help="JSON lines: camera, trigger, exposure_ns, sha256 of each frame sent")
    args = parser.parse_args()

    with open(args.rig, "rb") as f:
        rig = tomllib.load(f)
    cameras = [c["name"] for c in rig["camera"]]
    sizes = [(c["width"], c["height"]) for c in rig["camera"]]
    period_s = 1.0 / rig["fps"]
    images = recorded_frames(args.recording, cameras)
    for camera, (width, height), frames in zip(cameras, sizes, images):
        if len(frames[0]) != width * height * 3:
            sys.exit(f"{args.recording}: `{camera}` images are not {width}×{height}")

    iox2.set_log_level_from_env_or(iox2.LogLevel.Warn)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    services = [(service_name(rig["name"], c), open_camera_service(node, rig["name"], c)) for c in cameras]
    publishers = [
        s.publisher_builder()
        .initial_max_slice_len(w * h * 3)
        .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
        .create()
        for (_, s), (w, h) in zip(services, sizes)
    ]
    if args.wait_subscribers:
        wait_for_subscribers(services, args.wait_subscribers, args.wait_timeout_s)
        for publisher in publishers:
            publisher.update_connections()

    manifest = open(args.manifest, "w") if args.manifest else None
    start = time.monotonic()
    sent = 0
    for trigger in range(args.triggers):
        delay = start + trigger * period_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        # One hardware trigger exposes every camera at once: one stamp,
        # Unix-epoch nanoseconds from CLOCK_REALTIME.
        exposure_ns = time.time_ns()
        for camera, publisher, (width, height), frames in zip(cameras, publishers, sizes, images):
            rgb = frames[trigger % len(frames)]
            publish(publisher, width, height, trigger, exposure_ns, rgb)
            sent += 1
            if manifest:
                digest = hashlib.sha256(rgb).hexdigest()
                line = {"camera": camera, "trigger": trigger, "exposure_ns": exposure_ns, "sha256": digest}
                manifest.write(json.dumps(line) + "\n")
    if manifest:
        manifest.close()
    seconds = time.monotonic() - start
    print(f"sent {sent} frames ({len(cameras)} cameras × {args.triggers} triggers) in {seconds:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
