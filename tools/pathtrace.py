"""Path-traced recordings of the face model, made outside tofu's own renderer.

The ICT-FaceKit face model (../shared/facemodel/ict-facekit) rendered by
Mitsuba 3 (PyPI `mitsuba`, variant scalar_rgb: path tracing with soft
rectangle area lights, shadows and inter-reflection, a Gaussian pixel
filter) from a randomised rig, with its own procedural skin albedo, camera
response, vignetting, sensor noise and JPEG compression; written with the
Python MCAP and Foxglove libraries in the layout `tofu replay` reads, with
the true face of every frame on /ground_truth/face (tofu.FaceGroundTruth,
the schema copied from the shipped sample recording).

A validation source only: nothing here is tofu's code, and a recording made
here is never trained or tuned on.

    python tools/pathtrace.py --seed 3001 --frames 6 --out recordings/pathtraced/pt-3001.mcap
"""

import argparse
import io
import json
import math
import pathlib
import sys
import tempfile
import time

import numpy as np
from PIL import Image

REPO = pathlib.Path(__file__).resolve().parents[1]
FACE_MODEL = REPO.parent / "shared" / "facemodel" / "ict-facekit"
FACE_VERTICES = 9409  # the face region: the output topology of tofu
SKIPPED_MATERIALS = {"M_LacrimalFluid", "M_EyeBlend", "M_EyeOcclusion"}
# Radiance of the constant environment (the backdrop) against key lights of 6–12.
BACKDROPS = {"dark": 0.02, "grey": 0.1, "light": 0.3, "bright": 0.8}


# --- the face model -------------------------------------------------------

def load_safetensors(path):
    """The tensors of a .safetensors file as float32 numpy arrays."""
    raw = path.read_bytes()
    length = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + length])
    data = raw[8 + length:]
    dtypes = {"F16": np.float16, "F32": np.float32}
    return {
        name: np.frombuffer(data[a:b], dtype=dtypes[v["dtype"]]).reshape(v["shape"]).astype(np.float32)
        for name, v in header.items() if name != "__metadata__"
        for a, b in [v["data_offsets"]]
    }


def load_topology(path):
    """Per material, triangles as (vertex, texcoord) index pairs; the texcoords."""
    texcoords, groups, material = [], {}, None
    for line in path.read_text().splitlines():
        if line.startswith("vt "):
            texcoords.append([float(x) for x in line.split()[1:3]])
        elif line.startswith("usemtl "):
            material = line.split()[1]
        elif line.startswith("f "):
            corners = [tuple(int(i) - 1 for i in c.split("/")[:2]) for c in line.split()[1:]]
            for k in range(1, len(corners) - 1):  # a fan: quads into two triangles
                groups.setdefault(material, []).append((corners[0], corners[k], corners[k + 1]))
    return groups, np.array(texcoords, dtype=np.float32)


class FaceModel:
    def __init__(self):
        shapes = load_safetensors(FACE_MODEL / "shapes.safetensors")
        self.neutral, self.identity, self.expression = shapes["neutral"], shapes["identity"], shapes["expression"]
        indices = json.loads((FACE_MODEL / "vertex_indices.json").read_text())
        self.expression_names = indices["expressions"]
        self.landmarks = indices["idx_to_landmark_verts"]
        self.groups, self.texcoords = load_topology(FACE_MODEL / "generic_neutral_mesh.obj")

    def vertices_m(self, identity, expression):
        """Model vertices (model frame: Y up, +Z forward), metres."""
        cm = (self.neutral + np.tensordot(identity, self.identity, 1)
              + np.tensordot(expression, self.expression, 1))
        return cm / 100.0


def off_span_displacement(model, rms_m, rng):
    """A head displacement (metres, model frame) that no identity, expression,
    rigid motion or scale of the model explains over the face region: smooth
    Gaussian bumps along the neutral skin's normals (face, head and neck),
    their least-squares fit by all of those subtracted from the whole head,
    scaled to `rms_m` root mean square over the face."""
    skin = 11248  # face + head and neck: the model's first two vertex groups
    neutral = model.neutral / 100.0
    triangles = np.array([[c[0] for c in tri] for group in model.groups.values() for tri in group])
    a, b, c = (neutral[triangles[:, k]] for k in range(3))
    face_normals = np.cross(b - a, c - a)
    normals = np.zeros_like(neutral)
    for k in range(3):
        np.add.at(normals, triangles[:, k], face_normals)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    height = np.zeros(len(neutral))
    for _ in range(16):
        centre = neutral[rng.integers(FACE_VERTICES)]
        radius = rng.uniform(0.012, 0.025)
        amplitude = rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0)
        height[:skin] += amplitude * np.exp(-np.sum((neutral[:skin] - centre) ** 2, axis=1) / (2 * radius ** 2))
    displacement = normals * height[:, None]
    arm = neutral - neutral[:FACE_VERTICES].mean(axis=0)
    columns = [*(model.identity / 100.0), *(model.expression / 100.0)]
    for axis in np.eye(3):
        columns.append(np.broadcast_to(axis, neutral.shape))
        columns.append(np.cross(axis, arm))
    columns.append(arm)
    basis = np.stack([col.reshape(-1) for col in columns], axis=1).astype(np.float64)
    rows = 3 * FACE_VERTICES
    for _ in range(2):
        flat = displacement.reshape(-1).astype(np.float64)
        coefficients = np.linalg.lstsq(basis[:rows], flat[:rows], rcond=None)[0]
        displacement = (flat - basis @ coefficients).reshape(neutral.shape)
    rms = np.sqrt(np.mean(np.sum(displacement[:FACE_VERTICES] ** 2, axis=1)))
    return (displacement * (rms_m / rms)).astype(np.float32)


# --- what is sampled per recording ----------------------------------------

def expression_track(model, frames, rng):
    """Smooth bumps of expression over the frames: a wide jaw opening,
    blinks, smiles, raised brows and a few others, at random times."""
    weights = np.zeros((frames, len(model.expression_names)), dtype=np.float32)
    t = np.arange(frames, dtype=np.float32)

    def bump(name, peak, centre, width):
        weights[:, model.expression_names.index(name)] += peak * np.exp(-0.5 * ((t - centre) / width) ** 2)

    bump("jawOpen", rng.uniform(0.6, 0.95), rng.uniform(0.3, 0.7) * frames, rng.uniform(0.8, 1.5))
    for side in ("_L", "_R"):
        bump("eyeBlink" + side, rng.uniform(0.7, 1.0), rng.uniform(0, frames), 0.7)
        bump("mouthSmile" + side, rng.uniform(0.2, 0.8), rng.uniform(0, frames), rng.uniform(1, 3))
        bump("browInnerUp" + side, rng.uniform(0.2, 0.9), rng.uniform(0, frames), rng.uniform(1, 3))
        bump("browOuterUp" + side, rng.uniform(0.0, 0.7), rng.uniform(0, frames), rng.uniform(1, 3))
    for name in rng.choice(["mouthFunnel", "mouthPucker", "cheekPuff_L", "mouthStretch_R",
                            "mouthFrown_L", "noseSneer_R", "jawLeft", "mouthRollLower"], 3, replace=False):
        bump(name, rng.uniform(0.2, 0.7), rng.uniform(0, frames), rng.uniform(1, 2.5))
    return np.clip(weights, 0.0, 1.0)


def rotation(yaw, pitch, roll):
    """World-from-local rotation: yaw about Y, then pitch about X, then roll about Z."""
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return ry @ rx @ rz


def head_poses(frames, rng):
    """Per frame, world_from_head (R, t): a small smooth rigid motion."""
    amplitude = rng.uniform(0.02, 0.06, 3)  # radians
    phase = rng.uniform(0, 2 * math.pi, 3)
    shift = rng.uniform(-0.004, 0.004, 3)
    poses = []
    for k in range(frames):
        s = k / max(frames - 1, 1)
        angles = amplitude * np.sin(2 * math.pi * s + phase)
        poses.append((rotation(*angles), shift * math.sin(math.pi * s)))
    return poses


def rig(cameras, rng, args):
    """Cameras on an arc around the face: (name, K, R camera_from_world, t)."""
    out = []
    yaws = np.linspace(-args.yaw_deg, args.yaw_deg, cameras)
    target = np.array([0.0, -0.02, 0.02])
    for i, yaw in enumerate(yaws):
        pitch = math.radians((5 if i % 2 else -4) + rng.uniform(-2, 2))
        distance = args.distance_m * rng.uniform(0.96, 1.04)
        yaw = math.radians(yaw + rng.uniform(-3, 3))
        centre = target + distance * np.array([math.sin(yaw) * math.cos(pitch), math.sin(pitch),
                                               math.cos(yaw) * math.cos(pitch)])
        forward = (target + rng.uniform(-0.01, 0.01, 3)) - centre
        z = forward / np.linalg.norm(forward)
        x = np.cross(np.array([0.0, -1.0, 0.0]), z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        roll = math.radians(rng.uniform(-2, 2))
        x, y = math.cos(roll) * x + math.sin(roll) * y, -math.sin(roll) * x + math.cos(roll) * y
        R = np.stack([x, y, z])
        focal = args.focal_px * rng.uniform(0.985, 1.015)
        K = np.array([[focal, 0, (args.width - 1) / 2 + rng.uniform(-6, 6)],
                      [0, focal, (args.height - 1) / 2 + rng.uniform(-6, 6)], [0, 0, 1]])
        out.append((f"cam{i:02d}", K, R, -R @ centre))
    return out


# --- appearance -------------------------------------------------------------

def value_noise(size, cells, rng):
    """Smooth noise in 0…1 on a size² grid: random values on a cells² lattice, bicubic."""
    lattice = Image.fromarray((rng.random((cells, cells)) * 255).astype(np.uint8))
    return np.asarray(lattice.resize((size, size), Image.BICUBIC), dtype=np.float32) / 255.0


def landmark_uvs(model):
    """Texture coordinates of each landmark vertex (the first corner that uses it)."""
    first = {}
    for triangles in model.groups.values():
        for triangle in triangles:
            for v, vt in triangle:
                first.setdefault(v, vt)
    return np.array([model.texcoords[first[v]] for v in model.landmarks])


def polygon_mask(size, polygon_uv, blur_px):
    from PIL import ImageDraw, ImageFilter
    mask = Image.new("L", (size, size), 0)
    points = [(u * size, (1 - v) * size) for u, v in polygon_uv]
    ImageDraw.Draw(mask).polygon(points, fill=255)
    return np.asarray(mask.filter(ImageFilter.GaussianBlur(blur_px)), dtype=np.float32) / 255.0


def polyline_mask(size, polyline_uv, width_px, blur_px):
    from PIL import ImageDraw, ImageFilter
    mask = Image.new("L", (size, size), 0)
    points = [(u * size, (1 - v) * size) for u, v in polyline_uv]
    ImageDraw.Draw(mask).line(points, fill=255, width=int(width_px), joint="curve")
    return np.asarray(mask.filter(ImageFilter.GaussianBlur(blur_px)), dtype=np.float32) / 255.0


def skin_albedo(model, rng, size=1024):
    """A skin albedo texture (linear RGB): a random tone, blotchy tone
    variation, freckles and pores, redder lips, darker brows."""
    tone = rng.choice([[0.62, 0.45, 0.36], [0.55, 0.38, 0.29], [0.45, 0.30, 0.22],
                       [0.32, 0.21, 0.15], [0.20, 0.13, 0.09], [0.66, 0.50, 0.42]])
    tone = np.array(tone) * rng.uniform(0.9, 1.1, 3)
    albedo = np.ones((size, size, 3), np.float32) * tone
    blotch = value_noise(size, 24, rng) - 0.5
    redness = value_noise(size, 12, rng) - 0.5
    albedo *= 1 + 0.25 * blotch[..., None]
    albedo[..., 0] *= 1 + 0.15 * redness
    from PIL import ImageFilter
    pores = rng.normal(0, 1, (size, size)).astype(np.float32)
    pores = np.asarray(Image.fromarray(np.clip(128 + 40 * pores, 0, 255).astype(np.uint8)).filter(
        ImageFilter.GaussianBlur(0.8)), np.float32) / 40.0 - 3.2
    albedo *= (1 + 0.05 * pores)[..., None]
    freckles = (rng.random((size, size)) > 0.9985).astype(np.float32)
    freckles = np.asarray(Image.fromarray((freckles * 255).astype(np.uint8)).filter(
        ImageFilter.GaussianBlur(1.5)), np.float32) / 255.0 * rng.uniform(0, 4)
    albedo *= (1 - np.clip(freckles, 0, 0.5) * 0.6)[..., None]

    uv = landmark_uvs(model)
    lips = np.clip(polygon_mask(size, uv[48:60], 2.0) - polygon_mask(size, uv[60:68], 1.0), 0, 1)
    lip_colour = np.array([0.55, 0.22, 0.22]) * rng.uniform(0.6, 1.1) * (tone / tone.mean()) ** 0.3
    albedo = albedo * (1 - lips[..., None]) + lips[..., None] * lip_colour * (1 + 0.1 * blotch[..., None])
    texel_per_uv = size
    brow_width = 0.012 * texel_per_uv
    brow_colour = tone * rng.uniform(0.25, 0.5)
    for brow in (uv[17:22], uv[22:27]):
        mask = polyline_mask(size, brow, brow_width, 2.0) * (0.6 + 0.4 * value_noise(size, 96, rng))
        albedo = albedo * (1 - mask[..., None]) + mask[..., None] * brow_colour
    return np.clip(albedo, 0.01, 0.95)


# --- rendering --------------------------------------------------------------

def write_ply(path, positions, texcoords, triangles):
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(positions)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float u\nproperty float v\n"
        f"element face {len(triangles)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    # Mitsuba reads texture rows from the top: v is flipped.
    vertices = np.hstack([positions, texcoords * [1, -1] + [0, 1]]).astype("<f4")
    faces = np.empty(len(triangles), dtype=[("n", "u1"), ("i", "<i4", 3)])
    faces["n"], faces["i"] = 3, triangles
    path.write_bytes(header.encode() + vertices.tobytes() + faces.tobytes())


class Renderer:
    def __init__(self, model, cameras, rng, args, workdir):
        import mitsuba as mi
        mi.set_variant("scalar_rgb")
        self.mi, self.model, self.cameras, self.args, self.workdir = mi, model, cameras, args, workdir
        albedo = skin_albedo(model, rng)
        self.albedo_path = workdir / "albedo.exr"
        mi.Bitmap(np.ascontiguousarray(albedo, dtype=np.float32)).write(str(self.albedo_path))
        # Per material, render vertices: one per (vertex, texcoord) pair.
        self.parts = {}
        for material, triangles in model.groups.items():
            if material in SKIPPED_MATERIALS:
                continue
            pairs = {}
            index = np.array([[pairs.setdefault(c, len(pairs)) for c in t] for t in triangles], np.int32)
            order = np.array(list(pairs.keys()), np.int64)
            self.parts[material] = (order[:, 0], model.texcoords[order[:, 1]], index)
        iris = rng.choice([[0.25, 0.15, 0.08], [0.12, 0.18, 0.28], [0.2, 0.22, 0.12], [0.06, 0.04, 0.03]])
        self.colours = {
            "M_GumsTongue": [0.45, 0.12, 0.12], "M_Teeth": [0.55, 0.52, 0.44],
            "M_ScleraLeft": [0.62, 0.58, 0.55], "M_ScleraRight": [0.62, 0.58, 0.55],
            "M_IrisLeft": iris, "M_IrisRight": iris, "M_EyeLashes": [0.03, 0.02, 0.02],
            # The back of the head shares texture space with the face: its tone only.
            "M_BackHead": np.median(albedo.reshape(-1, 3), axis=0).tolist(),
        }
        key_yaw, fill_yaw = rng.uniform(-50, 50), rng.uniform(-60, 60)
        # Lights behind the cameras (a rectangle is opaque: nearer, it could
        # hide the face from a camera), radiance scaled to the same light on
        # the face as from 1 m.
        key_m, fill_m = args.distance_m * rng.uniform(1.3, 1.7), args.distance_m * rng.uniform(1.4, 1.9)
        self.lights = [self.rectangle_light(key_yaw, rng.uniform(10, 40), key_m, rng.uniform(0.25, 0.5) * key_m,
                                            rng.uniform(6, 12) * self.warmth(rng)),
                       self.rectangle_light(fill_yaw, rng.uniform(-20, 20), fill_m, rng.uniform(0.5, 1.0) * fill_m,
                                            rng.uniform(1, 4) * self.warmth(rng))]
        # The backdrop: from a dark studio to a bright cyclorama.
        level = BACKDROPS[args.backdrop] if args.backdrop != "random" else rng.choice(list(BACKDROPS.values()))
        self.ambient = level * rng.uniform(0.7, 1.3)

    @staticmethod
    def warmth(rng):
        w = rng.uniform(-1, 1)
        return np.array([1 + 0.12 * w, 1.0, 1 - 0.15 * w])

    def rectangle_light(self, yaw_deg, pitch_deg, distance, size, radiance):
        mi = self.mi
        yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
        centre = distance * np.array([math.sin(yaw) * math.cos(pitch), math.sin(pitch),
                                      math.cos(yaw) * math.cos(pitch)])
        to_world = mi.ScalarTransform4f().look_at(origin=centre.tolist(), target=[0, 0, 0], up=[0, 1, 0]) \
            @ mi.ScalarTransform4f().scale([size, size, 1])
        return {"type": "rectangle", "to_world": to_world,
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": radiance.tolist()}}}

    def scene(self, world_vertices, camera):
        mi = self.mi
        name, K, R, t = camera
        centre = -R.T @ t
        fov = math.degrees(2 * math.atan(self.args.width / (2 * K[0, 0])))
        sensor = {
            "type": "perspective", "fov": fov, "fov_axis": "x",
            # Mitsuba's principal point offset runs opposite to pixel coordinates.
            "principal_point_offset_x": -(K[0, 2] - (self.args.width - 1) / 2) / self.args.width,
            "principal_point_offset_y": -(K[1, 2] - (self.args.height - 1) / 2) / self.args.height,
            "to_world": mi.ScalarTransform4f().look_at(origin=centre.tolist(), target=(centre + R[2]).tolist(),
                                                       up=(-R[1]).tolist()),
            "film": {"type": "hdrfilm", "width": self.args.width, "height": self.args.height,
                     "rfilter": {"type": "gaussian", "stddev": 0.5}},
            "sampler": {"type": "independent", "sample_count": self.args.spp},
        }
        scene = {"type": "scene", "integrator": {"type": "path", "max_depth": 3}, "sensor": sensor,
                 "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": [self.ambient] * 3}}}
        for k, light in enumerate(self.lights):
            scene[f"light{k}"] = light
        for material, (vertices, texcoords, index) in self.parts.items():
            path = self.workdir / f"{material}.ply"
            write_ply(path, world_vertices[vertices], texcoords, index)
            if material == "M_Face":
                reflectance = {"type": "bitmap", "filename": str(self.albedo_path), "raw": True}
            else:
                reflectance = {"type": "rgb", "value": self.colours.get(material, [0.3, 0.2, 0.2])}
            scene[material] = {"type": "ply", "filename": str(path), "face_normals": False,
                               "bsdf": {"type": "diffuse", "reflectance": reflectance}}
        return mi.load_dict(scene)

    def render(self, world_vertices, camera):
        """Linear RGB (H, W, 3) of one camera."""
        return np.array(self.mi.render(self.scene(world_vertices, camera), spp=self.args.spp))


def face_box(camera, landmarks_world, width, height):
    """The pixel box of the face's landmarks in a camera (left, top, right, bottom)."""
    _, K, R, t = camera
    p = (K @ (R @ landmarks_world.T + t[:, None])).T
    uv = p[:, :2] / p[:, 2:]
    left, top = np.clip(uv.min(axis=0).astype(int), 0, [width - 1, height - 1])
    right, bottom = np.clip(uv.max(axis=0).astype(int) + 1, [left + 1, top + 1], [width, height])
    return left, top, right, bottom


def developed(linear, box, rng, args):
    """A camera's image from linear radiance: exposure and white balance,
    vignetting, shot and read noise, a tone curve, 8 bits, JPEG."""
    h, w, _ = linear.shape
    # Exposed on the face as an operator would: its bright skin near full
    # scale, give or take; the backdrop falls where it falls.
    left, top, right, bottom = box
    face = linear[top:bottom, left:right].mean(axis=2)
    linear = linear * (0.8 / max(np.percentile(face, 95), 1e-6))
    y, x = np.mgrid[0:h, 0:w]
    radius2 = ((x - w / 2) ** 2 + (y - h / 2) ** 2) / (w / 2) ** 2
    vignette = 1 - rng.uniform(0.05, 0.25) * radius2
    image = linear * rng.uniform(0.8, 1.25) * rng.uniform(0.92, 1.08, 3) * vignette[..., None]
    image = image + rng.normal(0, 1, image.shape) * np.sqrt(np.clip(image, 0, None) * 0.0004 + 0.00002)
    image = np.clip(image, 0, None)
    gamma = rng.uniform(2.0, 2.4)
    image = np.clip(image, 0, 1) ** (1 / gamma)
    image = image * image * (3 - 2 * image) * 0.25 + image * 0.75  # a gentle S-curve
    buffer = io.BytesIO()
    Image.fromarray((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)).save(
        buffer, "JPEG", quality=int(rng.integers(args.jpeg_quality[0], args.jpeg_quality[1] + 1)))
    return buffer.getvalue()


# --- the recording ----------------------------------------------------------

def ground_truth_class():
    """tofu.FaceGroundTruth, from the schema of the shipped sample recording."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader
    with open(REPO / "recordings" / "sample-8cam.mcap", "rb") as f:
        schemas = make_reader(f).get_summary().schemas.values()
    schema = next(s for s in schemas if s.name == "tofu.FaceGroundTruth")
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("tofu.FaceGroundTruth"))


def quaternion(R):
    """(x, y, z, w) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return x, y, z, w


def write_recording(path, cameras, frames, args):
    """frames: per frame (exposure_ns, {camera: jpeg}, truth fields)."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from mcap_protobuf.writer import Writer
    FaceGroundTruth = ground_truth_class()
    first_ns = frames[0][0]
    with open(path, "wb") as f, Writer(f) as writer:
        transforms = FrameTransforms()
        for name, K, R, t in cameras:
            calibration = CameraCalibration(frame_id=name, width=args.width, height=args.height,
                                            distortion_model="plumb_bob", D=[0.0] * 5,
                                            K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(),
                                            P=np.hstack([K, np.zeros((3, 1))]).ravel().tolist())
            calibration.timestamp.FromNanoseconds(first_ns)
            writer.write_message(f"/{name}/calibration", calibration, log_time=first_ns, publish_time=first_ns)
            transform = transforms.transforms.add(parent_frame_id="world", child_frame_id=name)
            transform.timestamp.FromNanoseconds(first_ns)
            centre = -R.T @ t
            transform.translation.x, transform.translation.y, transform.translation.z = centre.tolist()
            q = quaternion(R.T)
            transform.rotation.x, transform.rotation.y, transform.rotation.z, transform.rotation.w = q
        writer.write_message("/tf", transforms, log_time=first_ns, publish_time=first_ns)
        for exposure_ns, jpegs, truth in frames:
            for name, jpeg in jpegs.items():
                image = CompressedImage(frame_id=name, data=jpeg, format="jpeg")
                image.timestamp.FromNanoseconds(exposure_ns)
                writer.write_message(f"/{name}/image", image, log_time=exposure_ns, publish_time=exposure_ns)
            message = FaceGroundTruth(frame_id="world", vertex_count=FACE_VERTICES,
                                      vertices_f32le=truth["vertices"].astype("<f4").tobytes(),
                                      identity=truth["identity"].tolist(), expression=truth["expression"].tolist())
            message.timestamp.FromNanoseconds(exposure_ns)
            message.head_translation.x, message.head_translation.y, message.head_translation.z = truth["t"].tolist()
            (message.head_rotation.x, message.head_rotation.y,
             message.head_rotation.z, message.head_rotation.w) = quaternion(truth["R"])
            writer.write_message("/ground_truth/face", message, log_time=exposure_ns, publish_time=exposure_ns)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--cameras", type=int, default=8)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=376)
    parser.add_argument("--focal-px", type=float, default=950.0)
    parser.add_argument("--distance-m", type=float, default=1.0)
    parser.add_argument("--yaw-deg", type=float, default=60.0, help="cameras from -yaw to +yaw")
    parser.add_argument("--spp", type=int, default=32, help="samples per pixel")
    parser.add_argument("--identity-scale", type=float, default=0.8, help="identity ~ N(0, 1)·scale")
    parser.add_argument("--off-span-mm", type=float, default=0.0,
                        help="displace the face off the model's span by this RMS over the face, mm")
    parser.add_argument("--backdrop", choices=["random", *BACKDROPS], default="random")
    parser.add_argument("--jpeg-quality", type=int, nargs=2, default=[90, 97])
    parser.add_argument("--out", required=True, type=pathlib.Path)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    model = FaceModel()
    identity = rng.normal(0, 1, len(model.identity)).astype(np.float32) * args.identity_scale
    expressions = expression_track(model, args.frames, rng)
    poses = head_poses(args.frames, rng)
    cameras = rig(args.cameras, rng, args)
    off_span = (off_span_displacement(model, args.off_span_mm / 1000.0, rng)
                if args.off_span_mm > 0 else 0.0)
    start_ns = 1_766_000_000_000_000_000 + args.seed * 1_000_000_000
    frames = []
    with tempfile.TemporaryDirectory() as workdir:
        renderer = Renderer(model, cameras, rng, args, pathlib.Path(workdir))
        for k in range(args.frames):
            started = time.monotonic()
            R, t = poses[k]
            world = (model.vertices_m(identity, expressions[k]) + off_span) @ R.T + t
            landmarks = world[model.landmarks]
            jpegs = {camera[0]: developed(renderer.render(world, camera),
                                          face_box(camera, landmarks, args.width, args.height), rng, args)
                     for camera in cameras}
            truth = {"vertices": world[:FACE_VERTICES], "identity": identity, "expression": expressions[k],
                     "R": R, "t": t}
            frames.append((start_ns + round(k * 1e9 / 30), jpegs, truth))
            print(f"frame {k + 1}/{args.frames}: {time.monotonic() - started:.0f} s", file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_recording(args.out, cameras, frames, args)
    print(f"{args.out}: {args.frames} frames × {args.cameras} cameras, seed {args.seed}")


if __name__ == "__main__":
    main()
