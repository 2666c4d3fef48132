"""Whether a recording's calibrations agree with its images at a known
surface: per camera, the image shift (pixels) that makes its colours at
the surface's vertices agree best with the other cameras' colours there.
A consistent rig lands within about a pixel for every camera (no occlusion
or shading is modelled, so outer cameras read slightly outwards); a wrong
principal point, pose or image-axis convention shows as a shift of several
pixels in the cameras it affects.

    python tools/calibration_consistency.py REC.mcap [--frame K] [--truth TRUTH.npz]

The surface is the recording's true face (/ground_truth/face, or `verts` of
a truth file in the layout of ../shared/recordings/pathtraced); cameras
from /tf and /camXX/calibration, images from /camXX/image (JPEG or PNG).
Needs numpy, pillow, mcap and mcap-protobuf-support
(tools/requirements-pathtrace.txt).
"""

import argparse
import io

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image

FACING = 0.6  # cosine between the vertex normal and the view direction
SHIFTS = np.arange(-3.0, 3.01, 0.5)  # pixels tried along each image axis


def rotation(q):
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def read(path, frame):
    """Per camera its K, camera→world rotation and centre, and frame `frame`'s
    image; the true faces of every frame."""
    intrinsics, poses, images, truths, counts = {}, {}, {}, [], {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, message in reader.iter_decoded_messages():
            topic = channel.topic
            if topic.endswith("/calibration"):
                intrinsics[topic.split("/")[1]] = np.array(message.K).reshape(3, 3)
            elif topic == "/tf":
                for t in message.transforms:
                    p = t.translation
                    poses[t.child_frame_id] = (rotation(t.rotation), np.array([p.x, p.y, p.z]))
            elif topic.endswith("/image"):
                camera = topic.split("/")[1]
                counts[camera] = counts.get(camera, 0) + 1
                if counts[camera] == frame + 1:
                    rgb = Image.open(io.BytesIO(message.data)).convert("RGB")
                    images[camera] = np.asarray(rgb, dtype=np.float32) / 255
            elif topic == "/ground_truth/face":
                truths.append(np.frombuffer(message.vertices_f32le, dtype="<f4").reshape(-1, 3))
    return intrinsics, poses, images, truths


def fan(polygon):
    """A polygon's triangles around its first corner."""
    return [[polygon[0], polygon[i], polygon[i + 1]] for i in range(1, len(polygon) - 1)]


def vertex_normals(points, faces):
    normals = np.zeros_like(points)
    face_normals = np.cross(points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]])
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    return normals / (np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12)


def bilinear(image, x, y):
    """Colours at pixel positions (pixel centres at integers) and whether
    each lies inside the image."""
    h, w, _ = image.shape
    inside = (x >= 0) & (y >= 0) & (x <= w - 1.001) & (y <= h - 1.001)
    x, y = np.clip(x, 0, w - 1.001), np.clip(y, 0, h - 1.001)
    x0, y0 = x.astype(int), y.astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx
    bottom = image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy, inside


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording")
    parser.add_argument("--frame", type=int, default=0)
    parser.add_argument("--truth", help="truth file (npz with `verts`) instead of /ground_truth/face")
    parser.add_argument("--faces", default="../shared/facemodel/ict-facekit/generic_neutral_mesh.obj",
                        help="an OBJ of the face topology (its polygons within the face region are used)")
    args = parser.parse_args()

    intrinsics, poses, images, truths = read(args.recording, args.frame)
    surface = (np.load(args.truth)["verts"] if args.truth else truths)[args.frame].astype(np.float64)
    faces = np.array([triangle for line in open(args.faces) if line.startswith("f ")
                      for triangle in fan([int(v.split("/")[0]) - 1 for v in line.split()[1:]])])
    faces = faces[(faces < len(surface)).all(1)]
    normals = vertex_normals(surface, faces)

    cameras = sorted(images)
    pixels, facing = {}, {}
    for camera in cameras:
        camera_to_world, centre = poses[camera]
        in_camera = (surface - centre) @ camera_to_world  # world → camera: Rᵀ(X − c)
        projected = in_camera @ intrinsics[camera].T
        pixels[camera] = projected[:, :2] / projected[:, 2:3]
        towards = centre - surface
        towards /= np.linalg.norm(towards, axis=1, keepdims=True)
        facing[camera] = (normals * towards).sum(1) > FACING
    others_colour = {c: bilinear(images[c], pixels[c][:, 0], pixels[c][:, 1]) for c in cameras}

    def disagreement(camera, dx, dy):
        colour, inside = bilinear(images[camera], pixels[camera][:, 0] + dx, pixels[camera][:, 1] + dy)
        total, count = 0.0, 0
        for other in cameras:
            if other == camera:
                continue
            other_colour, other_inside = others_colour[other]
            both = facing[camera] & facing[other] & inside & other_inside
            if both.sum() < 100:
                continue
            a, b = colour[both], other_colour[both]
            # Each camera's gain divided out.
            total += (((a / a.mean(0)) - (b / b.mean(0))) ** 2).sum()
            count += both.sum()
        return total / max(count, 1)

    print(f"{args.recording}, frame {args.frame}: per camera, the shift that agrees best with the others")
    for camera in cameras:
        costs = {(dx, dy): disagreement(camera, dx, dy) for dx in SHIFTS for dy in SHIFTS}
        (dx, dy), best = min(costs.items(), key=lambda item: item[1])
        print(f"{camera}: ({dx:+.1f}, {dy:+.1f}) px, disagreement {best:.4f} (unshifted {costs[(0.0, 0.0)]:.4f})")


if __name__ == "__main__":
    main()
