#!/usr/bin/env python3
"""Reads a replay's .rrd with rerun's own SDK (a local catalog server and a
dataframe query) and checks that the reconstructed mesh `/world/face` has one
row per frame set, each with the expected vertex count, and that its
triangles are logged once as static data; with --landmarks, that
`/world/face/landmarks` has that many points in every frame."""

import argparse
import sys

import rerun as rr


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("rrd")
    parser.add_argument("--frames", type=int, required=True, help="frame sets expected")
    parser.add_argument("--vertices", type=int, required=True, help="mesh vertices expected")
    parser.add_argument("--landmarks", type=int, help="landmark points expected per frame")
    args = parser.parse_args()

    with rr.server.Server(datasets={"replay": [args.rrd]}) as server:
        dataset = server.client().get_dataset("replay")
        face = dataset.filter_contents(["/world/face"])
        per_frame = face.reader(index="frame").to_arrow_table()
        static = face.reader(index=None).to_arrow_table()
        landmarks = None
        if args.landmarks is not None:
            landmarks = (
                dataset.filter_contents(["/world/face/landmarks"]).reader(index="frame").to_arrow_table()
            )

    problems = []
    positions = [c for c in per_frame.column_names if c.endswith("Mesh3D:vertex_positions")]
    if not positions:
        problems.append("no /world/face vertex_positions column")
    else:
        counts = [len(row) if row is not None else 0 for row in per_frame.column(positions[0]).to_pylist()]
        if len(counts) != args.frames:
            problems.append(f"{len(counts)} frames with a mesh, expected {args.frames}")
        if any(n != args.vertices for n in counts):
            problems.append(f"vertex counts {counts}, expected {args.vertices} each")
    triangles = [c for c in static.column_names if c.endswith("Mesh3D:triangle_indices")]
    if not triangles or static.num_rows != 1:
        problems.append("triangle indices are not logged once as static data")

    if landmarks is not None:
        columns = [c for c in landmarks.column_names if c.endswith("Points3D:positions")]
        counts = [len(r) if r is not None else 0 for r in landmarks.column(columns[0]).to_pylist()] if columns else []
        if len(counts) != args.frames or any(n != args.landmarks for n in counts):
            problems.append(f"landmark counts {counts}, expected {args.landmarks} in each of {args.frames} frames")

    for problem in problems:
        print(f"{args.rrd}: {problem}", file=sys.stderr)
    if not problems:
        landmark_text = f", {args.landmarks} landmarks each" if args.landmarks is not None else ""
        print(f"{args.rrd}: /world/face has {args.frames} frames of {args.vertices} vertices{landmark_text}, static triangles")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
