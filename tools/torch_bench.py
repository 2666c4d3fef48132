#!/usr/bin/env python3
"""The ToFu architectures in PyTorch, with the same weights as tofu's, timed
stage by stage on the CPU or a CUDA GPU: the yardstick for
`cargo bench --bench model` (tools/bench-vs-pytorch.sh runs both in one go).

- reference: ResNet-34 feature nets and the reference V2V networks, weights
  rebuilt bit for bit from the parity fixture's recipe (its README §2), on 15
  views of 512x376 (fixture A's 4 views repeated), the fixture's hierarchy
  (1193 + 3415 refined vertices). Checked against the fixture's outputs
  first (feature map, global logits, local logits), so the timed networks
  are the reference's.
- lite: the shipped bundle's architecture and weights
  (models/tofu-lite.safetensors: one shared feature net at half resolution,
  4 global grids, 4^3 local grids) on 8 views of 512x376.

Stages as tofu runs them: feature net(s); global stage (projection,
bilinear sampling with zero padding, mean and variance over views, V2V,
soft-argmax); per refined level the upsampling (U [P; normals]) and the
local stage (sampling on every vertex's grid, V2V, soft-argmax); the final
upsampling. The lite model's colour-contrast channels are stood in for by
the mean and variance of the sampled colour (the same channel count).

    python tools/torch_bench.py [--arch reference|lite|both] [--device cpu|cuda]
        [--threads N] [--repeats R] [--json FILE]
"""

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.numpy import load_file

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = Path(os.environ.get("TOFU_FIXTURE", ROOT.parent / "shared" / "fixtures" / "tofu-reference-parity"))
BUNDLE = ROOT / "models" / "tofu-lite.safetensors"

# ---------------------------------------------------------------- networks


def bn_or_none(channels, batch_norm, dims):
    if not batch_norm:
        return nn.Identity()
    return nn.BatchNorm3d(channels) if dims == 3 else nn.BatchNorm2d(channels)


class Basic(nn.Module):
    """k^3 conv -> BN -> ReLU (`block.0`, `block.1`)."""

    def __init__(self, a, b, k, bn):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv3d(a, b, k, padding=(k - 1) // 2), bn_or_none(b, bn, 3), nn.ReLU(True)
        )

    def forward(self, x):
        return self.block(x)


class Res(nn.Module):
    """[3^3 conv -> BN -> ReLU -> 3^3 conv -> BN] + skip -> ReLU."""

    def __init__(self, a, b, bn):
        super().__init__()
        self.res_branch = nn.Sequential(
            nn.Conv3d(a, b, 3, padding=1), bn_or_none(b, bn, 3), nn.ReLU(True),
            nn.Conv3d(b, b, 3, padding=1), bn_or_none(b, bn, 3),
        )
        self.skip_con = (
            nn.Sequential(nn.Conv3d(a, b, 1), bn_or_none(b, bn, 3)) if a != b else nn.Identity()
        )

    def forward(self, x):
        return F.relu(self.res_branch(x) + self.skip_con(x))


class Up(nn.Module):
    def __init__(self, a, b, bn):
        super().__init__()
        self.block = nn.Sequential(
            nn.ConvTranspose3d(a, b, 2, stride=2), bn_or_none(b, bn, 3), nn.ReLU(True)
        )

    def forward(self, x):
        return self.block(x)


class EncoderDecoder(nn.Module):
    def __init__(self, w, bn):
        super().__init__()
        self.levels = len(w) - 1
        for i in range(1, self.levels + 1):
            setattr(self, f"skip_res{i}", Res(w[i - 1], w[i - 1], bn))
            setattr(self, f"encoder_res{i}", Res(w[i - 1], w[i], bn))
            setattr(self, f"decoder_res{i}", Res(w[i], w[i], bn))
            setattr(self, f"decoder_upsample{i}", Up(w[i], w[i - 1], bn))
        self.mid_res = Res(w[-1], w[-1], bn)

    def forward(self, x):
        skips = []
        for i in range(1, self.levels + 1):
            skips.append(getattr(self, f"skip_res{i}")(x))
            x = getattr(self, f"encoder_res{i}")(F.max_pool3d(x, 2))
        x = self.mid_res(x)
        for i in range(self.levels, 0, -1):
            x = getattr(self, f"decoder_upsample{i}")(getattr(self, f"decoder_res{i}")(x))
            x = x + skips[i - 1]
        return x


class V2V(nn.Module):
    def __init__(self, c):
        super().__init__()
        w, bn = c["widths"], c.get("batch_norm", True)
        s = c["stem_width"]
        self.front_layers = nn.Sequential(
            Basic(c["in_channels"], s, c.get("stem_kernel", 7), bn),
            Res(s, w[0], bn), Res(w[0], w[0], bn), Res(w[0], w[0], bn),
        )
        self.encoder_decoder = EncoderDecoder(w, bn)
        self.back_layers = nn.Sequential(
            Res(w[0], w[0], bn), Basic(w[0], w[0], 1, bn), Basic(w[0], w[0], 1, bn)
        )
        self.output_layer = nn.Conv3d(w[0], c["out_channels"], 1)

    def forward(self, x):
        return self.output_layer(self.back_layers(self.encoder_decoder(self.front_layers(x))))


class BasicBlock(nn.Module):
    def __init__(self, a, b, stride, bn):
        super().__init__()
        bias = not bn
        self.conv1 = nn.Conv2d(a, b, 3, stride, 1, bias=bias)
        self.bn1 = bn_or_none(b, bn, 2)
        self.conv2 = nn.Conv2d(b, b, 3, 1, 1, bias=bias)
        self.bn2 = bn_or_none(b, bn, 2)
        self.downsample = (
            nn.Sequential(nn.Conv2d(a, b, 1, stride, bias=bias), bn_or_none(b, bn, 2))
            if stride != 1 or a != b
            else None
        )

    def forward(self, x):
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + (self.downsample(x) if self.downsample is not None else x))


class Trunk(nn.Module):
    def __init__(self, c):
        super().__init__()
        bn = c.get("batch_norm", True)
        stem = c.get("stem_width", 64)
        self.conv1 = nn.Conv2d(3, stem, 7, 2, 3, bias=not bn)
        self.bn1 = bn_or_none(stem, bn, 2)
        a = stem
        for stage, (blocks, width) in enumerate(zip(c["blocks"], c["widths"])):
            layer = []
            for block in range(blocks):
                layer.append(BasicBlock(a, width, 2 if stage > 0 and block == 0 else 1, bn))
                a = width
            setattr(self, f"layer{stage + 1}", nn.Sequential(*layer))


class FeatureNet(nn.Module):
    """ResNet trunk with 1x1 score heads on layers 2-4, fused coarse to fine
    by corner-aligned bilinear upsampling (`feature_net.model.*`)."""

    def __init__(self, c):
        super().__init__()
        self.resnet34_32s = Trunk(c)
        w, out = c["widths"], c["out_channels"]
        self.score_8s = nn.Conv2d(w[1], out, 1)
        self.score_16s = nn.Conv2d(w[2], out, 1)
        self.score_32s = nn.Conv2d(w[3], out, 1)
        self.pad_to = max(1, c.get("pad_to_multiple", 1))

    def forward(self, x):
        h, w = x.shape[2:]
        m = self.pad_to
        if h % m or w % m:
            x = F.pad(x, (0, -w % m, 0, -h % m))
        size = x.shape[2:]
        t = self.resnet34_32s
        x = F.max_pool2d(F.relu(t.bn1(t.conv1(x))), 3, 2, 1)
        x2 = t.layer2(t.layer1(x))
        x3 = t.layer3(x2)
        x4 = t.layer4(x3)
        up = lambda a, like: F.interpolate(a, size=like.shape[2:], mode="bilinear", align_corners=True)
        s16 = self.score_16s(x3)
        s16 = s16 + up(self.score_32s(x4), s16)
        s8 = self.score_8s(x2)
        s8 = s8 + up(s16, s8)
        full = F.interpolate(s8, size=size, mode="bilinear", align_corners=True)
        return full[:, :, :h, :w]


# ------------------------------------------------------------- the stages


def project(points, projections, width, height):
    """(N, 3) world points through (V, 3, 4) -> grid_sample coordinates (V, 1, N, 2)."""
    homogeneous = torch.cat([points, torch.ones_like(points[:, :1])], 1)
    uvw = torch.einsum("vij,nj->vni", projections, homogeneous)
    u, v = uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2]
    grid = torch.stack([2 * u / (width - 1) - 1, 2 * v / (height - 1) - 1], -1)
    return grid.unsqueeze(1)


def sample_and_fuse(features, projections, points, width, height):
    """Mean and population variance over views of bilinear samples: (2C, N)."""
    grid = project(points, projections, width, height)
    samples = F.grid_sample(features, grid, align_corners=False, padding_mode="zeros")[:, :, 0]
    mean = samples.mean(0)
    return torch.cat([mean, (samples * samples).mean(0) - mean * mean], 0)


def soft_argmax(logits, positions):
    """(B, C, *grid) logits, (G, 3) positions -> (B, C, 3)."""
    p = torch.softmax(logits.flatten(2), -1)
    return p @ positions


def vertex_normals(points, faces):
    p0, p1, p2 = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    n = torch.zeros_like(points)
    n.index_add_(0, faces[:, 1], torch.cross(p2 - p1, p0 - p1, dim=1))
    n.index_add_(0, faces[:, 2], torch.cross(p0 - p2, p1 - p2, dim=1))
    n.index_add_(0, faces[:, 0], torch.cross(p1 - p0, p2 - p0, dim=1))
    return n / n.norm(dim=1, keepdim=True).clamp_min(1e-6)


class Model:
    """One architecture with its weights, hierarchy and grids on a device."""

    def __init__(self, name, config, global_sd, dense_sd, hierarchy, device):
        self.name, self.config, self.device = name, config, device
        self.global_features = FeatureNet(config["feature_net"])
        load(self.global_features, global_sd, "feature_net.model.")
        if config.get("shared_feature_net"):
            self.dense_features = self.global_features
        else:
            self.dense_features = FeatureNet(config["feature_net"])
            load(self.dense_features, dense_sd, "feature_net.model.")
        self.global_net = V2V(config["global_v2v"])
        load(self.global_net, global_sd, "sparse_point_net.global_net.")
        self.local_net = V2V(config["local_v2v"])
        load(self.local_net, dense_sd, "densify_net.local_net.")
        for net in (self.global_features, self.dense_features, self.global_net, self.local_net):
            net.eval().to(device)
        g = config["global_grid"]
        d, s = g["dim"], g["spacing"]
        c = torch.tensor(config.get("global_centre", [0.0, 0.0, 0.5]))
        axis = (torch.arange(d) - d // 2) * s
        gx, gy, gz = torch.meshgrid(axis, axis, axis, indexing="ij")
        self.global_grid = (torch.stack([gx, gy, gz], -1).reshape(-1, 3) + c).to(device)
        self.global_dim = d
        # One grid, as `cargo bench --bench model` times the global stage
        # (the lite bundle averages 4 rotated grids: 4x this stage).
        self.grids = 1
        lg = config["local_grid"]
        d, s = lg["dim"], lg["spacing"]
        axis = (torch.arange(d) - d // 2) * s
        ox, oy, oz = torch.meshgrid(axis, axis, axis, indexing="ij")
        self.offsets = torch.stack([ox, oy, oz], -1).reshape(-1, 3).to(device)
        self.local_dim = d
        self.h = {k: torch.from_numpy(v).to(device) for k, v in hierarchy.items()}
        self.levels = int(self.h["num_nodes"].shape[0])
        self.extra_channels = config["local_v2v"]["in_channels"] - 2 * 8 - 2

    def upsample(self, coarse, level):
        """Level `level + 1` points -> level `level` (U [P; normals])."""
        faces = self.h[f"faces_l{level + 1}"].long()
        stacked = torch.cat([coarse, vertex_normals(coarse, faces)], 0)
        rows, cols = self.h[f"U_l{level}_rows"].long(), self.h[f"U_l{level}_cols"].long()
        vals = self.h[f"U_l{level}_vals"].float()
        shape = [int(x) for x in self.h[f"U_l{level}_shape"].tolist()]
        out = torch.zeros(shape[0], 3, device=coarse.device)
        return out.index_add_(0, rows, vals[:, None] * stacked[cols])

    def global_stage(self, features, projections, width, height):
        volumes = []
        for _ in range(self.grids):
            fused = sample_and_fuse(features, projections, self.global_grid, width, height)
            volumes.append(fused.reshape(-1, *(self.global_dim,) * 3))
        logits = self.global_net(torch.stack(volumes))
        return soft_argmax(logits, self.global_grid).mean(0)

    def local_stage(self, features, colour, projections, up, level, width, height, chunk=512):
        uv = self.h[f"uv_l{level}"].float()
        cells = self.offsets.shape[0]
        out = []
        for first in range(0, up.shape[0], chunk):
            v = up[first:first + chunk]
            n = v.shape[0]
            points = (v[:, None, :] + self.offsets[None]).reshape(-1, 3)
            fused = sample_and_fuse(features, projections, points, width, height)
            parts = [fused.reshape(-1, n, cells)]
            if self.extra_channels > 0:
                c = sample_and_fuse(colour, projections, points, width, height)
                parts.append(c[: self.extra_channels].reshape(-1, n, cells))
            parts.append(uv[first:first + n].t()[:, :, None].expand(2, n, cells))
            volume = torch.cat(parts, 0).permute(1, 0, 2).reshape(n, -1, *(self.local_dim,) * 3)
            flow = soft_argmax(self.local_net(volume), self.offsets)[:, 0]
            out.append(v + flow)
        return torch.cat(out, 0)


def load(module, state_dict, prefix):
    own = {k[len(prefix):]: torch.from_numpy(np.ascontiguousarray(v))
           for k, v in state_dict.items() if k.startswith(prefix)}
    missing, unexpected = module.load_state_dict(own, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        sys.exit(f"weights under {prefix}: missing {missing[:5]}, unexpected {unexpected[:5]}")


# ------------------------------------------------------------------ weights


def recipe_tensor(entry, fixture_seed):
    """One tensor of the fixture's integer-hash recipe (README §2), bit for bit."""
    shape = entry["shape"]
    if entry["name"].endswith("num_batches_tracked"):
        return np.zeros(shape, np.int64)
    h = np.uint64(0xCBF29CE484222325)
    with np.errstate(over="ignore"):
        for c in entry["name"].encode():
            h = np.uint64((int(h) ^ c) * 0x100000001B3 % (1 << 64))
        seed = np.uint64(int(h) ^ fixture_seed)
        n = int(np.prod(shape)) if shape else 1
        i = np.arange(1, n + 1, dtype=np.uint64)
        z = seed + i * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    u = (z >> np.uint64(11)).astype(np.float64) * 2.0**-53
    a, b = float.fromhex(entry["a_hex"]), float.fromhex(entry["b_hex"])
    return (a + b * u).astype(np.float32).reshape(shape)


def reference_model(device):
    manifest = json.loads((FIXTURE / "weights_manifest.json").read_text())
    state = {}
    for model in ("sparse", "dense"):
        m = manifest["models"][model]
        seed = int(m["fixture_seed"], 16)
        state[model] = {t["name"]: recipe_tensor(t, seed) for t in m["tensors"]}
    config = {
        "feature_net": {"blocks": [3, 4, 6, 3], "widths": [64, 128, 256, 512], "out_channels": 8},
        "global_v2v": {"in_channels": 16, "out_channels": 341, "stem_width": 16,
                       "widths": [32, 64, 128, 128, 128, 128]},
        "local_v2v": {"in_channels": 18, "out_channels": 1, "stem_width": 16,
                      "widths": [32, 64, 128, 128]},
        "global_grid": {"dim": 32, "spacing": 1.0},
        "global_centre": [0.0, 0.0, 0.5],
        "local_grid": {"dim": 8, "spacing": 0.25},
    }
    hierarchy = load_file(str(FIXTURE / "hierarchy.safetensors"))
    return Model("reference", config, state["sparse"], state["dense"], hierarchy, device)


def lite_model(device):
    from safetensors import safe_open

    with safe_open(str(BUNDLE), "np") as f:
        config = json.loads(f.metadata()["tofu_rig.config"])
    tensors = load_file(str(BUNDLE))
    part = lambda p: {k[len(p):]: v for k, v in tensors.items() if k.startswith(p)}
    return Model("lite", config, part("global."), part("dense."), part("hierarchy."), device)


# ---------------------------------------------------------------- the run


def fixture_views(device, views):
    from PIL import Image

    cameras = json.loads((FIXTURE / "cameras.json").read_text())
    mean = np.array([0.485, 0.456, 0.406], np.float32)
    std = np.array([0.229, 0.224, 0.225], np.float32)
    images, projections = [], []
    for v in cameras["views"]:
        x = np.asarray(Image.open(FIXTURE / v["image"]).convert("RGB"), np.float32) / np.float32(255)
        y = ((x.astype(np.float64) - mean.astype(np.float64)) / std.astype(np.float64)).astype(np.float32)
        images.append(torch.from_numpy(y.transpose(2, 0, 1).copy()))
        k = torch.tensor(v["K"], dtype=torch.float32)
        rt = torch.tensor(v["RT"], dtype=torch.float32)
        projections.append(k @ rt)
    picks = [i % len(images) for i in range(views)]
    return (torch.stack([images[i] for i in picks]).to(device),
            torch.stack([projections[i] for i in picks]).to(device))


def check_reference(model, device):
    """The networks against the fixture's stored outputs (component tolerances)."""
    out = load_file(str(FIXTURE / "outputs.safetensors"))
    images, _ = fixture_views(device, 1)
    checks = {}
    with torch.no_grad():
        feat = model.global_features(images[:1])[0, :, ::4, ::4].cpu().numpy()
        checks["feat_view0_global"] = (np.abs(feat - out["feat_view0_global"]).max(), 5e-5)
        logits = model.global_net(torch.from_numpy(out["vol_global"]).to(device))[0].cpu().numpy()
        checks["logits_global_ch0"] = (np.abs(logits[0] - out["logits_global_ch0"]).max(), 5e-4)
        checks["logits_global_ch340"] = (np.abs(logits[340] - out["logits_global_ch340"]).max(), 5e-4)
        local = model.local_net(torch.from_numpy(out["local_feat_l2_first4"]).to(device)).cpu().numpy()
        checks["local_logits_l2_first4"] = (np.abs(local - out["local_logits_l2_first4"]).max(), 2e-4)
    for name, (diff, tol) in checks.items():
        print(f"parity {name}: max |diff| {diff:.2e} (tolerance {tol:.0e}) {'ok' if diff <= tol else 'FAILED'}")
    if any(diff > tol for diff, tol in checks.values()):
        sys.exit("the PyTorch reference does not match the fixture")
    return {k: float(d) for k, (d, _) in checks.items()}


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def run_set(model, inputs, projections, width, height, times):
    """One frame set, stage by stage; `times` collects seconds per stage."""
    def timed(stage, f):
        sync(inputs.device)
        started = time.perf_counter()
        out = f()
        sync(inputs.device)
        times.setdefault(stage, []).append(time.perf_counter() - started)
        return out

    with torch.no_grad():
        def features():
            g = model.global_features(inputs)
            d = g if model.dense_features is model.global_features else model.dense_features(inputs)
            return g, d
        feats, dense = timed("feature nets", features)
        if inputs.shape[2] != height:  # features at the input scale, sampled in full-image pixels
            scale = inputs.shape[2] / height
            projections = projections * torch.tensor([scale, scale, 1.0], device=inputs.device)[:, None]
            width, height = inputs.shape[3], inputs.shape[2]
        points = timed("global stage, one grid", lambda: model.global_stage(feats, projections, width, height))
        for level in range(model.levels - 2, 0, -1):
            up = timed(f"upsampling to level {level}", lambda: model.upsample(points, level))
            points = timed(f"local stage level {level} ({up.shape[0]} vertices)",
                           lambda: model.local_stage(dense, inputs, projections, up, level, width, height))
        timed("final upsampling", lambda: model.upsample(points, 0))


def bench(model, views, repeats, device):
    inputs, projections = fixture_views(device, views)
    width, height = inputs.shape[3], inputs.shape[2]
    scale = model.config.get("input_scale", 1.0)
    if scale != 1.0:
        inputs = F.interpolate(inputs, scale_factor=scale, mode="bilinear", align_corners=False)
    run_set(model, inputs, projections, width, height, {})  # warm-up
    times = {}
    for _ in range(repeats):
        started = time.perf_counter()
        run_set(model, inputs, projections, width, height, times)
        times.setdefault("one frame set, all stages", []).append(time.perf_counter() - started)
    rows = {stage: statistics.median(t) for stage, t in times.items()}
    for stage, seconds in rows.items():
        print(f"pytorch {model.name}: {stage}: {seconds:.3f} s")
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arch", choices=["reference", "lite", "both"], default="both")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    report = {
        "torch": torch.__version__,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or platform.machine(),
        "threads": torch.get_num_threads(),
        "command": " ".join(sys.argv),
    }
    print(f"pytorch {torch.__version__} on {report['device']}, {report['threads']} threads")
    if args.arch in ("reference", "both"):
        model = reference_model(device)
        report["reference_parity"] = check_reference(model, device)
        report["reference"] = bench(model, 15, args.repeats, device)
    if args.arch in ("lite", "both"):
        report["lite"] = bench(lite_model(device), 8, args.repeats, device)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
