#!/usr/bin/env python3
"""Writes a parity fixture's weights and hierarchy as the reference release
files: sparse_model.pth.tar and dense_model.pth.tar (torch.save zip archives)
and resampling_matrices_with_normals.pkl (psbody meshes, VT, scipy COO U, D,
A). Test data for `tofu convert-reference`, which must read files like these.

Needs numpy only. torch, scipy and psbody are not imported: stand-in classes
registered under their module paths make pickle write the same GLOBAL
references the real objects produce (torch.save's layout: <name>/data.pkl
protocol 2 with persistent storage ids, <name>/data/<key> raw little-endian
storages, <name>/version, <name>/byteorder).

usage: write_reference_format.py FIXTURE_DIR OUT_DIR
           [--pickle-protocol N] [--scipy-layout coords|rowcol]
       write_reference_format.py --samples OUT_DIR
           (tiny files for the reader's unit tests, tests/data/reference-format)
"""

import argparse
import collections
import json
import pathlib
import pickle
import struct
import sys
import types
import zipfile

import numpy as np


# --- stand-ins at the real module paths -------------------------------------

def _module(name):
    module = types.ModuleType(name)
    sys.modules[name] = module
    return module


torch = _module("torch")
torch_utils = _module("torch._utils")
psbody = _module("psbody")
psbody_mesh = _module("psbody.mesh")
psbody_mesh_mesh = _module("psbody.mesh.mesh")
scipy = _module("scipy")
scipy_sparse = _module("scipy.sparse")
scipy_coo = _module("scipy.sparse._coo")


def _place(module, obj, name):
    obj.__module__ = module.__name__
    obj.__qualname__ = name
    obj.__name__ = name
    setattr(module, name, obj)
    return obj


def _rebuild_tensor_v2(*args):
    raise NotImplementedError


def _rebuild_sparse_tensor(*args):
    raise NotImplementedError


_place(torch_utils, _rebuild_tensor_v2, "_rebuild_tensor_v2")
_place(torch_utils, _rebuild_sparse_tensor, "_rebuild_sparse_tensor")
STORAGE_CLASSES = {}
for dtype, name in [(np.float32, "FloatStorage"), (np.int64, "LongStorage")]:
    STORAGE_CLASSES[np.dtype(dtype)] = _place(torch, type(name, (), {}), name)


class Size(tuple):
    def __reduce__(self):
        return (Size, (tuple(self),))


_place(torch, Size, "Size")


class Layout:
    def __reduce__(self):
        return "sparse_coo"


torch.sparse_coo = Layout()
Layout.__module__ = "torch"


class Storage:
    def __init__(self, key, array):
        self.key = key
        self.array = np.ascontiguousarray(array).reshape(-1)


class Tensor:
    def __init__(self, storage, shape):
        self.storage = storage
        self.shape = tuple(shape)

    def __reduce_ex__(self, protocol):
        strides, step = [], 1
        for n in reversed(self.shape):
            strides.insert(0, step)
            step *= n
        return (
            _rebuild_tensor_v2,
            (self.storage, 0, self.shape, tuple(strides), False, collections.OrderedDict()),
        )


class SparseTensor:
    def __init__(self, indices, values, shape):
        self.args = (indices, values, Size(shape), True)

    def __reduce_ex__(self, protocol):
        return (_rebuild_sparse_tensor, (torch.sparse_coo, self.args))


class Mesh:
    def __init__(self, v, f):
        self.v = v
        self.f = f


_place(psbody_mesh_mesh, Mesh, "Mesh")


class coo_matrix:
    def __init__(self, shape, row, col, data, layout):
        self._shape = tuple(shape)
        self.maxprint = 50
        if layout == "coords":
            self.coords = (row, col)
        else:
            self.row, self.col = row, col
        self.data = data
        self.has_canonical_format = True


_place(scipy_coo, coo_matrix, "coo_matrix")


# --- torch.save ---------------------------------------------------------------

def torch_save(obj, path, storages):
    """torch.save's zip layout, pickle protocol 2."""

    class Pickler(pickle.Pickler):
        def persistent_id(self, value):
            if isinstance(value, Storage):
                klass = STORAGE_CLASSES[value.array.dtype]
                return ("storage", klass, value.key, "cpu", value.array.size)
            return None

    import io

    buffer = io.BytesIO()
    Pickler(buffer, protocol=2).dump(obj)
    name = path.name.split(".")[0]
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr(f"{name}/data.pkl", buffer.getvalue())
        archive.writestr(f"{name}/byteorder", "little")
        for storage in storages:
            archive.writestr(f"{name}/data/{storage.key}", storage.array.astype("<" + storage.array.dtype.str[1:]).tobytes())
        archive.writestr(f"{name}/version", "3\n")


class StateDict:
    """Builds tensors whose storages are numbered in insertion order."""

    def __init__(self):
        self.entries = collections.OrderedDict()
        self.storages = []

    def _storage(self, array):
        storage = Storage(str(len(self.storages)), array)
        self.storages.append(storage)
        return storage

    def tensor(self, array):
        array = np.asarray(array)
        return Tensor(self._storage(array), array.shape)

    def add(self, key, array):
        self.entries[key] = self.tensor(array)

    def add_sparse(self, key, shape, rows, cols, values):
        indices = self.tensor(np.stack([rows, cols]).astype(np.int64))
        values = self.tensor(np.asarray(values, dtype=np.float32))
        self.entries[key] = SparseTensor(indices, values, shape)


# --- fixture data --------------------------------------------------------------

def recipe(entry, fixture_seed):
    """The fixture's integer-hash weights (README §2), vectorised."""
    shape = tuple(entry["shape"])
    count = int(np.prod(shape)) if shape else 1
    seed = np.uint64(int(entry["tensor_seed"], 16))
    assert int(entry["tensor_seed"], 16) == fnv1a64(entry["name"]) ^ fixture_seed
    with np.errstate(over="ignore"):
        index = np.arange(1, count + 1, dtype=np.uint64)
        z = seed + index * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    u = (z >> np.uint64(11)).astype(np.float64) * 2.0 ** -53
    a = float.fromhex(entry["a_hex"])
    b = float.fromhex(entry["b_hex"])
    return (a + b * u).astype(np.float32).reshape(shape)


def fnv1a64(text):
    h = 0xCBF29CE484222325
    for c in text.encode():
        h = ((h ^ c) * 0x100000001B3) % 2**64
    return h


def read_safetensors(path):
    raw = path.read_bytes()
    (length,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + length])
    data = raw[8 + length :]
    dtypes = {"F32": np.float32, "I32": np.int32, "I64": np.int64, "F64": np.float64}
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        start, end = info["data_offsets"]
        out[name] = np.frombuffer(data[start:end], dtype=dtypes[info["dtype"]]).reshape(info["shape"])
    return out


def model_state(manifest, model, prefix):
    state = StateDict()
    info = manifest["models"][model]
    seed = int(info["fixture_seed"], 16) if isinstance(info["fixture_seed"], str) else info["fixture_seed"]
    for entry in info["tensors"]:
        key = prefix + entry["name"]
        if entry["dtype"] == "int64":
            state.add(key, np.array(entry.get("value", 0), dtype=np.int64))
        else:
            state.add(key, recipe(entry, seed))
    return state


def adjacency(faces, n):
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(np.concatenate([edges, edges[:, ::-1]]), axis=1), axis=0)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    return rows, cols, np.ones(len(rows), dtype=np.float32)


def write_samples(out):
    """Tiny files with every form the reader must handle."""
    state = StateDict()
    weight = np.arange(6, dtype=np.float32).reshape(2, 3)
    state.add("module.layer.weight", weight)
    # A transposed view: shape (3, 2), strides (1, 3) into the same storage.
    storage = state.entries["module.layer.weight"].storage
    state.entries["module.layer.weight_t"] = TransposedView(storage, (3, 2), (1, 3))
    state.add("module.layer.bn.num_batches_tracked", np.array(7, dtype=np.int64))
    state.add_sparse("module.mr.U_0", (2, 4), np.array([0, 1, 1]), np.array([3, 0, 2]), [0.5, 1.0, -2.0])
    torch_save({"epoch": 1, "model": state.entries}, out / "sample_state.pth.tar", state.storages)
    faces0 = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    for protocol, layout in [(2, "rowcol"), (4, "coords")]:
        resampling = {
            "M": [Mesh(np.zeros((4, 3)), np.asfortranarray(faces0)), Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]], dtype=np.int64))],
            "num_nodes": [np.int64(4), 3],
            "VT": [np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64), np.array([[0, 0], [1, 0], [1, 1]], dtype=">f8")],
            "U": [coo_matrix((4, 6), np.array([3, 0, 1, 2, 3, 3], dtype=np.int32), np.array([0, 0, 1, 2, 2, 5], dtype=np.int32),
                             np.array([0.5, 1.0, 1.0, 1.0, 0.5, 0.25]), layout)],
        }
        with open(out / f"sample_resampling_p{protocol}.pkl", "wb") as f:
            pickle.dump(resampling, f, protocol=protocol)


class TransposedView(Tensor):
    def __init__(self, storage, shape, strides):
        super().__init__(storage, shape)
        self.strides = strides

    def __reduce_ex__(self, protocol):
        return (
            _rebuild_tensor_v2,
            (self.storage, 0, self.shape, self.strides, False, collections.OrderedDict()),
        )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("fixture", type=pathlib.Path, nargs="?")
    parser.add_argument("out", type=pathlib.Path, nargs="?")
    parser.add_argument("--pickle-protocol", type=int, default=2)
    parser.add_argument("--scipy-layout", choices=["coords", "rowcol"], default="coords")
    parser.add_argument("--samples", type=pathlib.Path, help="write the reader's tiny test files here")
    args = parser.parse_args()
    if args.samples:
        args.samples.mkdir(parents=True, exist_ok=True)
        write_samples(args.samples)
        return
    if args.fixture is None or args.out is None:
        parser.error("FIXTURE_DIR and OUT_DIR are required")
    args.out.mkdir(parents=True, exist_ok=True)

    manifest = json.loads((args.fixture / "weights_manifest.json").read_text())
    h = read_safetensors(args.fixture / "hierarchy.safetensors")
    counts = [int(n) for n in h["num_nodes"]]
    levels = len(counts)

    # Global model: wrapped in a training dict, keys with DataParallel's prefix.
    sparse = model_state(manifest, "sparse", "module.")
    torch_save({"epoch": 30, "model": sparse.entries}, args.out / "sparse_model.pth.tar", sparse.storages)

    # Dense model: the bare state dict with the resampler's sparse buffers.
    dense = model_state(manifest, "dense", "")
    for l in range(levels - 1):
        rows, cols, vals = (h[f"U_l{l}_{k}"] for k in ("rows", "cols", "vals"))
        dense.add_sparse(f"densify_net.mr.U_{l}", tuple(int(n) for n in h[f"U_l{l}_shape"]), rows, cols, vals)
        coarse = h[f"coarse_in_fine_l{l + 1}"]
        dense.add_sparse(
            f"densify_net.mr.D_{l}", (counts[l + 1], counts[l]),
            np.arange(counts[l + 1]), coarse, np.ones(counts[l + 1], dtype=np.float32),
        )
        dense.add_sparse(f"densify_net.mr.A_{l}", (counts[l], counts[l]), *adjacency(h[f"faces_l{l}"], counts[l]))
    torch_save(dense.entries, args.out / "dense_model.pth.tar", dense.storages)

    def coo(shape, rows, cols, vals):
        return coo_matrix(shape, rows.astype(np.int32), cols.astype(np.int32), vals.astype(np.float64), args.scipy_layout)

    resampling = {
        "M": [Mesh(h[f"template_l{l}"].astype(np.float64), h[f"faces_l{l}"].astype(np.uint32)) for l in range(levels)],
        "num_nodes": counts,
        "VT": [h[f"uv_l{l}"].astype(np.float64) for l in range(levels)],
        "VW": [np.ones(n) for n in counts],
        "U": [
            coo(tuple(int(n) for n in h[f"U_l{l}_shape"]), h[f"U_l{l}_rows"], h[f"U_l{l}_cols"], h[f"U_l{l}_vals"])
            for l in range(levels - 1)
        ],
        "D": [
            coo((counts[l + 1], counts[l]), np.arange(counts[l + 1]), h[f"coarse_in_fine_l{l + 1}"], np.ones(counts[l + 1]))
            for l in range(levels - 1)
        ],
        "A": [coo((n, n), *adjacency(h[f"faces_l{l}"], n)) for l, n in enumerate(counts[:-1])],
    }
    with open(args.out / "resampling_matrices_with_normals.pkl", "wb") as f:
        pickle.dump(resampling, f, protocol=args.pickle_protocol)
    for name in ("sparse_model.pth.tar", "dense_model.pth.tar", "resampling_matrices_with_normals.pkl"):
        print(f"wrote {args.out / name} ({(args.out / name).stat().st_size} bytes)")


if __name__ == "__main__":
    main()
