"""How much of a replay's error is pose and size: every set's output mesh
(`tofu replay REC.mcap --out DIR`: DIR/frame_NNNNNN.obj, metres, world)
against the recording's true face (/ground_truth/face, or `verts` of a
truth file in the layout of ../shared/recordings/pathtraced), as it is,
rigidly aligned (Kabsch) and aligned with a scale (Umeyama), medians over
the face region's vertices.

    python tools/align_to_truth.py REC.mcap DIR [TRUTH.npz]

Needs numpy, mcap and mcap-protobuf-support (tools/requirements-pathtrace.txt).
"""

import sys

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def true_faces(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, _, truth in reader.iter_decoded_messages(topics=["/ground_truth/face"]):
            yield np.frombuffer(truth.vertices_f32le, dtype="<f4").reshape(-1, 3)


def obj_vertices(path):
    with open(path) as f:
        return np.array([[float(x) for x in line.split()[1:4]] for line in f if line.startswith("v ")])


def aligned(source, target, with_scale):
    """`source` moved onto `target` by the least-squares rotation and
    translation (and scale); the rotation angle in degrees and the scale."""
    cs, ct = source.mean(0), target.mean(0)
    a, b = source - cs, target - ct
    u, s, vt = np.linalg.svd(a.T @ b)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rotation = (u @ d @ vt).T
    scale = (s * np.diag(d)).sum() / (a ** 2).sum() if with_scale else 1.0
    angle = np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1)))
    return scale * a @ rotation.T + ct, angle, scale


def main():
    recording, folder = sys.argv[1], sys.argv[2]
    truths = np.load(sys.argv[3])["verts"] if len(sys.argv) > 3 else true_faces(recording)
    for k, truth in enumerate(truths):
        truth = truth.astype(np.float64)
        output = obj_vertices(f"{folder}/frame_{k:06d}.obj")[: len(truth)]
        mm = lambda p: 1000 * np.median(np.linalg.norm(p - truth, axis=1))
        offset = 1000 * (truth - output).mean(0)
        rigid, angle, _ = aligned(output, truth, False)
        scaled, _, scale = aligned(output, truth, True)
        print(f"set {k}: v2v {mm(output):.2f} mm; truth − output centroid {np.round(offset, 1)} mm; "
              f"rigidly aligned {mm(rigid):.2f} mm (turned {angle:.2f}°); "
              f"with scale {mm(scaled):.2f} mm (scale {scale:.4f})")


if __name__ == "__main__":
    main()
