//! The reference implementation's released files, converted to a model
//! bundle: `sparse_model.pth.tar` (global model) and `dense_model.pth.tar`
//! (dense model), both `torch.save` zip archives, and
//! `resampling_matrices_with_normals.pkl` (mesh hierarchy: `psbody.mesh`
//! meshes, UVs, scipy COO upsampling matrices). Nothing is executed: the
//! pickles are read as value trees ([`super::pickle`]) and interpreted here.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use super::pickle::{self, Value};
use crate::mesh::hierarchy::MeshHierarchy;
use crate::model::bundle::ModelBundle;
use crate::model::config::ModelConfig;

/// Why a reference file cannot be converted; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum ReferenceError {
    /// The file cannot be read.
    #[error("{path}: cannot read: {source}")]
    Read {
        /// The file.
        path: String,
        /// I/O failure.
        source: std::io::Error,
    },
    /// A checkpoint that is not a zip archive (older torch pickles).
    #[error(
        "{path}: not a torch zip archive ({problem}); files saved by torch < 1.6 must be re-saved with a current torch"
    )]
    NotAnArchive {
        /// The file.
        path: String,
        /// What the zip reader said.
        problem: String,
    },
    /// A pickle that cannot be read.
    #[error("{path}: {entry}: {source}")]
    Pickle {
        /// The file.
        path: String,
        /// The pickle within it (the file itself for a bare pickle).
        entry: String,
        /// What is wrong.
        source: pickle::PickleError,
    },
    /// The contents are not what the reference writes.
    #[error("{path}: {problem}")]
    Content {
        /// The file.
        path: String,
        /// What is wrong, naming the entry.
        problem: String,
    },
    /// The weights do not build the reference networks.
    #[error("{path}: not the reference architecture: {source}")]
    Architecture {
        /// The checkpoint.
        path: String,
        /// candle's error building the network.
        source: candle_core::Error,
    },
}

impl ReferenceError {
    /// The file the error is about.
    pub fn path(&self) -> &str {
        match self {
            ReferenceError::Read { path, .. }
            | ReferenceError::NotAnArchive { path, .. }
            | ReferenceError::Pickle { path, .. }
            | ReferenceError::Content { path, .. }
            | ReferenceError::Architecture { path, .. } => path,
        }
    }
}

/// A COO sparse tensor of a checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseCoo {
    /// Dense shape (rows, columns).
    pub shape: (usize, usize),
    /// Row of each entry.
    pub rows: Vec<i64>,
    /// Column of each entry.
    pub cols: Vec<i64>,
    /// Value of each entry.
    pub values: Vec<f32>,
}

/// A checkpoint's state dict, read without torch.
#[derive(Debug, Default)]
pub struct StateDict {
    /// Floating-point tensors (as f32) by key, `module.` prefix stripped.
    pub tensors: HashMap<String, Tensor>,
    /// Sparse COO buffers by key.
    pub sparse: HashMap<String, SparseCoo>,
    /// Integer entries (BatchNorm `num_batches_tracked`), not needed at inference.
    pub skipped: Vec<String>,
}

/// The three released files.
#[derive(Debug, Clone)]
pub struct ReferenceFiles {
    /// `sparse_model.pth.tar` (global model).
    pub sparse_model: PathBuf,
    /// `dense_model.pth.tar` (dense model).
    pub dense_model: PathBuf,
    /// `resampling_matrices_with_normals.pkl`.
    pub resampling: PathBuf,
}

/// What a conversion found, for the user.
#[derive(Debug)]
pub struct Conversion {
    /// The converted bundle.
    pub bundle: ModelBundle,
    /// What the global checkpoint held.
    pub global: StateDict,
    /// What the dense checkpoint held.
    pub dense: StateDict,
    /// The upsampling matrices came from the dense checkpoint's
    /// `densify_net.mr.U_l` buffers (which replace the pickle's, as in the
    /// reference) rather than from the resampling pickle.
    pub upsampling_from_checkpoint: bool,
}

/// Converts the released files into a reference-architecture bundle; the
/// weights are checked by building the network from it.
pub fn convert(files: &ReferenceFiles) -> Result<Conversion, ReferenceError> {
    let mut global = read_state_dict(&files.sparse_model)?;
    let mut dense = read_state_dict(&files.dense_model)?;
    let mut arrays = read_resampling(&files.resampling)?;
    let from_checkpoint = replace_upsampling(&mut arrays, &dense.sparse);
    let hierarchy = arrays
        .hierarchy()
        .map_err(|problem| ReferenceError::Content {
            path: files.resampling.display().to_string(),
            problem,
        })?;
    let bundle = ModelBundle {
        config: ModelConfig::reference(),
        global: std::mem::take(&mut global.tensors),
        dense: std::mem::take(&mut dense.tensors),
        hierarchy,
        shape_prior: None,
        surface_prior: None,
    };
    crate::model::tofu::Tofu::new(&bundle, &Device::Cpu).map_err(|e| {
        let which = if e.to_string().contains("densify_net") {
            &files.dense_model
        } else {
            &files.sparse_model
        };
        ReferenceError::Architecture {
            path: which.display().to_string(),
            source: e,
        }
    })?;
    global.tensors = bundle.global.clone();
    dense.tensors = bundle.dense.clone();
    Ok(Conversion {
        bundle,
        global,
        dense,
        upsampling_from_checkpoint: from_checkpoint,
    })
}

/// The dense checkpoint's `densify_net.mr.U_{l}` buffers, when present for
/// every level, replace the pickle's matrices (the reference loads them
/// over the ones it built from the pickle).
fn replace_upsampling(arrays: &mut HierarchyArrays, sparse: &HashMap<String, SparseCoo>) -> bool {
    let levels = arrays.upsampling.len();
    let found: Vec<&SparseCoo> = (0..levels)
        .filter_map(|l| sparse.get(&format!("densify_net.mr.U_{l}")))
        .collect();
    if levels == 0 || found.len() != levels {
        return false;
    }
    arrays.upsampling = found.into_iter().cloned().collect();
    true
}

/// Reads a `torch.save` zip archive's state dict: the dict itself, or its
/// `model` (or `state_dict`) entry.
pub fn read_state_dict(path: &Path) -> Result<StateDict, ReferenceError> {
    let origin = path.display().to_string();
    let fail = |problem: String| ReferenceError::Content {
        path: origin.clone(),
        problem,
    };
    let file = std::fs::File::open(path).map_err(|source| ReferenceError::Read {
        path: origin.clone(),
        source,
    })?;
    let mut archive = zip::ZipArchive::new(file).map_err(|e| ReferenceError::NotAnArchive {
        path: origin.clone(),
        problem: e.to_string(),
    })?;
    let pickle_name = archive
        .file_names()
        .filter_map(|name| name.ok().map(|name| name.into_owned()))
        .find(|name| name.ends_with("/data.pkl") || name == "data.pkl")
        .ok_or_else(|| fail("no data.pkl in the archive".into()))?;
    let prefix = pickle_name.trim_end_matches("data.pkl").to_string();
    let mut read_entry = |name: &str| -> Result<Vec<u8>, String> {
        let mut entry = archive
            .by_name(name)
            .map_err(|e| format!("entry `{name}`: {e}"))?;
        let mut bytes = Vec::with_capacity(entry.size() as usize);
        entry
            .read_to_end(&mut bytes)
            .map_err(|e| format!("entry `{name}`: {e}"))?;
        Ok(bytes)
    };
    let root = pickle::read(&read_entry(&pickle_name).map_err(&fail)?).map_err(|source| {
        ReferenceError::Pickle {
            path: origin.clone(),
            entry: pickle_name.clone(),
            source,
        }
    })?;
    let state = ["model", "state_dict"]
        .iter()
        .find_map(|key| root.get(key))
        .unwrap_or(&root);
    let Value::Dict(entries) = state else {
        return Err(fail("the checkpoint is not a dict of tensors".into()));
    };
    let mut storages = Storages {
        read: &mut |key: &str| read_entry(&format!("{prefix}data/{key}")),
        cache: HashMap::new(),
    };
    let mut out = StateDict::default();
    for (key, value) in entries {
        let Some(key) = key.as_str() else { continue };
        let key = key.strip_prefix("module.").unwrap_or(key).to_string();
        let problem = |e: String| fail(format!("entry `{key}`: {e}"));
        match tensor_kind(value) {
            TensorKind::Dense(value) => {
                let array = storages.strided(value).map_err(problem)?;
                match array.floats() {
                    Some(floats) => {
                        let tensor = Tensor::from_vec(floats, array.shape.clone(), &Device::Cpu)
                            .map_err(|e| problem(e.to_string()))?;
                        out.tensors.insert(key, tensor);
                    }
                    None => out.skipped.push(key),
                }
            }
            TensorKind::Sparse(args) => {
                let coo = storages.sparse(args).map_err(problem)?;
                out.sparse.insert(key, coo);
            }
            TensorKind::Other => out.skipped.push(key),
        }
    }
    Ok(out)
}

enum TensorKind<'a> {
    /// `_rebuild_tensor_v2` arguments.
    Dense(&'a [Value]),
    /// `_rebuild_sparse_tensor` arguments.
    Sparse(&'a [Value]),
    Other,
}

/// Recognises torch's tensor rebuild calls (through `_rebuild_parameter`
/// and any `BUILD` state).
fn tensor_kind(value: &Value) -> TensorKind<'_> {
    match value {
        Value::Build { object, .. } => tensor_kind(object),
        Value::Call { callable, args } => match (callable.global(), args.items()) {
            (Some(("torch._utils", "_rebuild_tensor_v2")), Some(args)) => TensorKind::Dense(args),
            (Some(("torch._utils", "_rebuild_sparse_tensor")), Some(args)) => {
                TensorKind::Sparse(args)
            }
            (Some(("torch._utils", "_rebuild_parameter")), Some([data, ..])) => tensor_kind(data),
            _ => TensorKind::Other,
        },
        _ => TensorKind::Other,
    }
}

/// An n-dimensional array read from a pickle, row-major.
#[derive(Debug, Clone)]
struct Array {
    shape: Vec<usize>,
    data: ArrayData,
}

#[derive(Debug, Clone)]
enum ArrayData {
    Float(Vec<f64>),
    Int(Vec<i64>),
}

impl Array {
    fn floats(&self) -> Option<Vec<f32>> {
        match &self.data {
            ArrayData::Float(v) => Some(v.iter().map(|&x| x as f32).collect()),
            ArrayData::Int(_) => None,
        }
    }

    fn ints(&self) -> Vec<i64> {
        match &self.data {
            ArrayData::Int(v) => v.clone(),
            ArrayData::Float(v) => v.iter().map(|&x| x as i64).collect(),
        }
    }

    fn as_f64(&self) -> Vec<f64> {
        match &self.data {
            ArrayData::Float(v) => v.clone(),
            ArrayData::Int(v) => v.iter().map(|&x| x as f64).collect(),
        }
    }

    fn len(&self) -> usize {
        self.shape.iter().product()
    }
}

/// An element type by kind (`f`, `i`, `u`, `b`) and size in bytes.
#[derive(Debug, Clone, Copy)]
struct Element {
    kind: u8,
    size: usize,
    big_endian: bool,
}

impl Element {
    fn of_torch_storage(class: &str) -> Option<Element> {
        let (kind, size) = match class {
            "DoubleStorage" => (b'f', 8),
            "FloatStorage" => (b'f', 4),
            "HalfStorage" => (b'f', 2),
            "BFloat16Storage" => (b'B', 2),
            "LongStorage" => (b'i', 8),
            "IntStorage" => (b'i', 4),
            "ShortStorage" => (b'i', 2),
            "CharStorage" => (b'i', 1),
            "ByteStorage" => (b'u', 1),
            "BoolStorage" => (b'b', 1),
            _ => return None,
        };
        Some(Element {
            kind,
            size,
            big_endian: false,
        })
    }

    /// Decodes `count` elements from `bytes`.
    fn decode(&self, bytes: &[u8], count: usize) -> Result<ArrayData, String> {
        if bytes.len() < count * self.size {
            return Err(format!(
                "{} bytes of data for {count} elements of {} bytes",
                bytes.len(),
                self.size
            ));
        }
        let word = |i: usize| -> u64 {
            let mut raw = [0u8; 8];
            let chunk = &bytes[i * self.size..(i + 1) * self.size];
            if self.big_endian {
                raw[8 - self.size..].copy_from_slice(chunk);
                u64::from_be_bytes(raw) >> (8 * (8 - self.size))
            } else {
                raw[..self.size].copy_from_slice(chunk);
                u64::from_le_bytes(raw)
            }
        };
        let sign_extend = |w: u64| {
            let shift = 64 - 8 * self.size as u32;
            ((w << shift) as i64) >> shift
        };
        Ok(match (self.kind, self.size) {
            (b'f', 8) => ArrayData::Float((0..count).map(|i| f64::from_bits(word(i))).collect()),
            (b'f', 4) => ArrayData::Float(
                (0..count)
                    .map(|i| f32::from_bits(word(i) as u32) as f64)
                    .collect(),
            ),
            (b'f', 2) => ArrayData::Float(
                (0..count)
                    .map(|i| half::f16::from_bits(word(i) as u16).to_f64())
                    .collect(),
            ),
            (b'B', 2) => ArrayData::Float(
                (0..count)
                    .map(|i| half::bf16::from_bits(word(i) as u16).to_f64())
                    .collect(),
            ),
            (b'i', _) => ArrayData::Int((0..count).map(|i| sign_extend(word(i))).collect()),
            (b'u' | b'b', _) => ArrayData::Int((0..count).map(|i| word(i) as i64).collect()),
            (kind, size) => return Err(format!("element type {}{size}", kind as char)),
        })
    }
}

/// The archive's storages, read once each.
struct Storages<'a> {
    read: &'a mut dyn FnMut(&str) -> Result<Vec<u8>, String>,
    cache: HashMap<String, (ArrayData, usize)>,
}

impl Storages<'_> {
    /// `_rebuild_tensor_v2(storage, offset, size, stride, ...)` gathered
    /// into a row-major array.
    fn strided(&mut self, args: &[Value]) -> Result<Array, String> {
        let [storage, offset, size, stride, ..] = args else {
            return Err("tensor rebuild with too few arguments".into());
        };
        let (data, numel) = self.storage(storage)?;
        let offset = offset.as_int().ok_or("storage offset is not an integer")? as usize;
        let shape = usizes(size).ok_or("tensor size is not a tuple of integers")?;
        let strides = usizes(stride).ok_or("tensor stride is not a tuple of integers")?;
        if strides.len() != shape.len() {
            return Err("size and stride differ in length".into());
        }
        let count: usize = shape.iter().product();
        let last = offset
            + shape
                .iter()
                .zip(&strides)
                .map(|(&n, &s)| n.saturating_sub(1) * s)
                .sum::<usize>();
        if count > 0 && last >= numel {
            return Err(format!(
                "view reaches element {last} of a storage of {numel}"
            ));
        }
        let index = |flat: usize| {
            let mut rest = flat;
            let mut at = offset;
            for (&n, &s) in shape.iter().zip(&strides).rev() {
                at += (rest % n) * s;
                rest /= n;
            }
            at
        };
        let data = match data {
            ArrayData::Float(v) => ArrayData::Float((0..count).map(|i| v[index(i)]).collect()),
            ArrayData::Int(v) => ArrayData::Int((0..count).map(|i| v[index(i)]).collect()),
        };
        Ok(Array { shape, data })
    }

    /// The storage of a persistent id `('storage', torch.XStorage, key, location, numel)`.
    fn storage(&mut self, id: &Value) -> Result<(&ArrayData, usize), String> {
        let Value::Persistent(id) = id else {
            return Err("tensor data is not a storage reference".into());
        };
        let items = id.items().ok_or("storage reference is not a tuple")?;
        let [_, class, key, _, numel, ..] = items else {
            return Err("storage reference with too few fields".into());
        };
        let class = class.global().map(|(_, name)| name).unwrap_or_default();
        let element =
            Element::of_torch_storage(class).ok_or_else(|| format!("storage type `{class}`"))?;
        let key = key
            .as_str()
            .ok_or("storage key is not a string")?
            .to_string();
        let numel = numel.as_int().ok_or("storage size is not an integer")? as usize;
        if !self.cache.contains_key(&key) {
            let bytes = (self.read)(&key)?;
            let data = element.decode(&bytes, numel)?;
            self.cache.insert(key.clone(), (data, numel));
        }
        let (data, numel) = &self.cache[&key];
        Ok((data, *numel))
    }

    /// `_rebuild_sparse_tensor(torch.sparse_coo, (indices, values, size, ...))`.
    fn sparse(&mut self, args: &[Value]) -> Result<SparseCoo, String> {
        let [layout, data, ..] = args else {
            return Err("sparse rebuild with too few arguments".into());
        };
        if layout.global().map(|(_, n)| n) != Some("sparse_coo") {
            return Err("sparse layout other than COO".into());
        }
        let [indices, values, size, ..] = data.items().ok_or("sparse data is not a tuple")? else {
            return Err("sparse data with too few fields".into());
        };
        fn dense_args(v: &Value) -> Result<&[Value], String> {
            match tensor_kind(v) {
                TensorKind::Dense(args) => Ok(args),
                _ => Err("sparse indices or values are not tensors".into()),
            }
        }
        let indices = self.strided(dense_args(indices)?)?;
        let values = self.strided(dense_args(values)?)?;
        let size = match size {
            Value::Call { args, .. } => args.items().and_then(|a| a.first()).and_then(usizes),
            other => usizes(other),
        }
        .ok_or("sparse size is not a tuple of integers")?;
        let (&[rows, cols], &[_, nnz]) = (size.as_slice(), indices.shape.as_slice()) else {
            return Err(format!("sparse tensor of shape {size:?} is not a matrix"));
        };
        let index = indices.ints();
        let values = values
            .floats()
            .ok_or("sparse values are not floating point")?;
        if indices.shape[0] != 2 || values.len() != nnz {
            return Err("sparse indices and values disagree".into());
        }
        Ok(SparseCoo {
            shape: (rows, cols),
            rows: index[..nnz].to_vec(),
            cols: index[nnz..].to_vec(),
            values,
        })
    }
}

/// A tuple or list of counts.
fn usizes(value: &Value) -> Option<Vec<usize>> {
    value.items()?.iter().map(count).collect()
}

/// The resampling pickle's contents that inference needs.
#[derive(Debug, Clone)]
pub struct HierarchyArrays {
    /// `num_nodes`: vertices per level, finest first.
    pub vertex_counts: Vec<usize>,
    /// Triangles of each level, flat (F·3).
    pub faces: Vec<Vec<i64>>,
    /// UVs of each level, flat (N·2).
    pub uvs: Vec<Vec<f32>>,
    /// `U[l]`: level l+1 → l.
    pub upsampling: Vec<SparseCoo>,
}

impl HierarchyArrays {
    /// The checked hierarchy (a U without the normal block gets a zero one).
    pub fn hierarchy(&self) -> Result<MeshHierarchy, String> {
        let levels = self.vertex_counts.len();
        if self.faces.len() != levels
            || self.uvs.len() != levels
            || self.upsampling.len() + 1 != levels
        {
            return Err(format!(
                "{levels} levels in `num_nodes` but {} meshes in `M`, {} in `VT`, {} matrices in `U`",
                self.faces.len(),
                self.uvs.len(),
                self.upsampling.len()
            ));
        }
        let mut ints: HashMap<String, Vec<i64>> = HashMap::new();
        let mut floats: HashMap<String, Vec<f32>> = HashMap::new();
        ints.insert(
            "num_nodes".into(),
            self.vertex_counts.iter().map(|&n| n as i64).collect(),
        );
        for l in 0..levels {
            ints.insert(format!("faces_l{l}"), self.faces[l].clone());
            floats.insert(format!("uv_l{l}"), self.uvs[l].clone());
        }
        for (l, u) in self.upsampling.iter().enumerate() {
            let (fine, coarse) = (self.vertex_counts[l], self.vertex_counts[l + 1]);
            if u.shape != (fine, 2 * coarse) && u.shape != (fine, coarse) {
                return Err(format!(
                    "`U[{l}]` is {}×{}, expected {fine}×{} (or {fine}×{coarse} without normals)",
                    u.shape.0,
                    u.shape.1,
                    2 * coarse
                ));
            }
            let (rows, cols, vals) = canonical(u);
            ints.insert(format!("U_l{l}_rows"), rows);
            ints.insert(format!("U_l{l}_cols"), cols);
            ints.insert(
                format!("U_l{l}_shape"),
                vec![fine as i64, 2 * coarse as i64],
            );
            floats.insert(format!("U_l{l}_vals"), vals);
        }
        let missing = |name: &str| format!("no `{name}`");
        MeshHierarchy::from_arrays(
            |name| ints.get(name).cloned().ok_or_else(|| missing(name)),
            |name| floats.get(name).cloned().ok_or_else(|| missing(name)),
        )
    }
}

/// COO triplets sorted by (row, column) with duplicates summed, as scipy
/// interprets them.
fn canonical(u: &SparseCoo) -> (Vec<i64>, Vec<i64>, Vec<f32>) {
    let mut order: Vec<usize> = (0..u.values.len()).collect();
    order.sort_by_key(|&i| (u.rows[i], u.cols[i]));
    let (mut rows, mut cols, mut vals) = (Vec::new(), Vec::new(), Vec::<f32>::new());
    for i in order {
        if rows.last() == Some(&u.rows[i]) && cols.last() == Some(&u.cols[i]) {
            *vals.last_mut().expect("a previous entry") += u.values[i];
        } else {
            rows.push(u.rows[i]);
            cols.push(u.cols[i]);
            vals.push(u.values[i]);
        }
    }
    (rows, cols, vals)
}

/// Reads the resampling pickle: `M` (meshes: faces), `num_nodes`, `VT`
/// (UVs), `U` (upsampling matrices).
pub fn read_resampling(path: &Path) -> Result<HierarchyArrays, ReferenceError> {
    let origin = path.display().to_string();
    let fail = |problem: String| ReferenceError::Content {
        path: origin.clone(),
        problem,
    };
    let bytes = std::fs::read(path).map_err(|source| ReferenceError::Read {
        path: origin.clone(),
        source,
    })?;
    let root = pickle::read(&bytes).map_err(|source| ReferenceError::Pickle {
        path: origin.clone(),
        entry: path
            .file_name()
            .map_or_else(|| origin.clone(), |n| n.to_string_lossy().into_owned()),
        source,
    })?;
    let list = |key: &str| -> Result<&[Value], ReferenceError> {
        root.get(key)
            .and_then(Value::items)
            .ok_or_else(|| fail(format!("no list `{key}`")))
    };
    let vertex_counts = list("num_nodes")?
        .iter()
        .map(count)
        .collect::<Option<Vec<usize>>>()
        .ok_or_else(|| fail("`num_nodes` holds a non-count".into()))?;
    let faces = list("M")?
        .iter()
        .enumerate()
        .map(|(l, mesh)| {
            let f = attributes(mesh)
                .and_then(|state| state.get("f"))
                .ok_or_else(|| format!("`M[{l}]` has no faces `f`"))
                .and_then(ndarray)
                .map_err(|e| fail(format!("`M[{l}].f`: {e}")))?;
            match f.shape[..] {
                [_, 3] => Ok(f.ints()),
                _ => Err(fail(format!(
                    "`M[{l}].f` has shape {:?}, expected (F, 3)",
                    f.shape
                ))),
            }
        })
        .collect::<Result<Vec<_>, _>>()?;
    let uvs = list("VT")?
        .iter()
        .enumerate()
        .map(|(l, vt)| {
            let vt = ndarray(vt).map_err(|e| fail(format!("`VT[{l}]`: {e}")))?;
            match vt.shape[..] {
                [_, 2] => Ok(vt.as_f64().into_iter().map(|x| x as f32).collect()),
                _ => Err(fail(format!(
                    "`VT[{l}]` has shape {:?}, expected (N, 2)",
                    vt.shape
                ))),
            }
        })
        .collect::<Result<Vec<_>, _>>()?;
    let upsampling = list("U")?
        .iter()
        .enumerate()
        .map(|(l, u)| coo_matrix(u).map_err(|e| fail(format!("`U[{l}]`: {e}"))))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(HierarchyArrays {
        vertex_counts,
        faces,
        uvs,
        upsampling,
    })
}

/// An object's attribute dict (`BUILD` state of a plain Python object).
fn attributes(value: &Value) -> Option<&Value> {
    match value {
        Value::Build { state, .. } => match state.as_ref() {
            // (dict, slots) form.
            Value::Tuple(parts) => parts.first(),
            state => Some(state),
        },
        _ => None,
    }
}

/// A non-negative count: a Python int or a numpy integer scalar.
fn count(value: &Value) -> Option<usize> {
    let as_usize = |i: i64| usize::try_from(i).ok();
    match value {
        Value::Int(i) => as_usize(*i),
        Value::Call { callable, args } if callable.global().map(|g| g.1) == Some("scalar") => {
            let [dtype, data] = args.items()? else {
                return None;
            };
            let element = numpy_element(dtype).ok()?;
            let bytes = data.as_bytes()?;
            match element.decode(&bytes, 1).ok()? {
                ArrayData::Int(v) => as_usize(v[0]),
                ArrayData::Float(v) => as_usize(v[0] as i64),
            }
        }
        _ => None,
    }
}

/// A numpy array: `_reconstruct(ndarray, (0,), b'b')` built with the state
/// `(version, shape, dtype, is_fortran, raw bytes)`.
fn ndarray(value: &Value) -> Result<Array, String> {
    let Value::Build { object, state } = value else {
        return Err("not a numpy array".into());
    };
    let is_array = matches!(object.as_ref(), Value::Call { callable, .. }
        if callable.global().map(|g| g.1) == Some("_reconstruct"));
    let state = state.items().ok_or("numpy array state is not a tuple")?;
    let [_, shape, dtype, fortran, data] = state else {
        return Err("numpy array state has an unknown layout".into());
    };
    if !is_array {
        return Err("not a numpy array".into());
    }
    let shape = usizes(shape).ok_or("numpy shape is not a tuple of integers")?;
    let element = numpy_element(dtype)?;
    let bytes = data
        .as_bytes()
        .ok_or("numpy data is not raw bytes (object array?)")?;
    let count = shape.iter().product();
    let data = element.decode(&bytes, count)?;
    let array = Array { shape, data };
    Ok(if fortran.as_int() == Some(1) {
        transposed(array)
    } else {
        array
    })
}

/// A column-major array reordered to row-major.
fn transposed(array: Array) -> Array {
    let shape = array.shape.clone();
    let n = array.len();
    let source = |flat: usize| {
        // Row-major index → column-major offset.
        let mut rest = flat;
        let mut coords = vec![0; shape.len()];
        for (d, &size) in shape.iter().enumerate().rev() {
            coords[d] = rest % size;
            rest /= size;
        }
        let mut offset = 0;
        for (d, &size) in shape.iter().enumerate().rev() {
            offset = offset * size + coords[d];
        }
        offset
    };
    let data = match array.data {
        ArrayData::Float(v) => ArrayData::Float((0..n).map(|i| v[source(i)]).collect()),
        ArrayData::Int(v) => ArrayData::Int((0..n).map(|i| v[source(i)]).collect()),
    };
    Array { shape, data }
}

/// `numpy.dtype('f8', False, True)` with optional `BUILD` state whose
/// second field is the byte order.
fn numpy_element(dtype: &Value) -> Result<Element, String> {
    let (call, state) = match dtype {
        Value::Build { object, state } => (object.as_ref(), Some(state.as_ref())),
        other => (other, None),
    };
    let Value::Call { args, .. } = call else {
        return Err("numpy dtype is not a dtype".into());
    };
    let code = args
        .items()
        .and_then(|a| a.first())
        .and_then(Value::as_str)
        .ok_or("numpy dtype without a type code")?;
    let kind = code.bytes().next().ok_or("empty numpy type code")?;
    let size: usize = code[1..]
        .parse()
        .map_err(|_| format!("numpy type `{code}`"))?;
    let order = state
        .and_then(Value::items)
        .and_then(|s| s.get(1))
        .and_then(Value::as_str)
        .unwrap_or("<");
    if !matches!(kind, b'f' | b'i' | b'u' | b'b') || !matches!(size, 1 | 2 | 4 | 8) {
        return Err(format!("numpy type `{code}` is not a number"));
    }
    Ok(Element {
        kind,
        size,
        big_endian: order == ">",
    })
}

/// A scipy COO matrix: attributes `row`, `col` (or `coords`), `data`,
/// `_shape` (or `shape`).
fn coo_matrix(value: &Value) -> Result<SparseCoo, String> {
    let state = attributes(value).ok_or("not a scipy sparse matrix")?;
    let field = |name: &str| state.get(name).ok_or_else(|| format!("no `{name}`"));
    let (rows, cols) = match state.get("coords") {
        Some(coords) => match coords.items() {
            Some([rows, cols]) => (ndarray(rows)?, ndarray(cols)?),
            _ => return Err("`coords` is not a (row, col) pair".into()),
        },
        None if state.get("indptr").is_some() => {
            return Err("a compressed (CSR/CSC) matrix; COO expected".into());
        }
        None => (ndarray(field("row")?)?, ndarray(field("col")?)?),
    };
    let data = ndarray(field("data")?)?;
    let shape = state
        .get("_shape")
        .or_else(|| state.get("shape"))
        .and_then(usizes)
        .ok_or("no `_shape`")?;
    let [r, c] = shape[..] else {
        return Err(format!("shape {shape:?} is not a matrix"));
    };
    let (rows, cols) = (rows.ints(), cols.ints());
    let values: Vec<f32> = data.as_f64().into_iter().map(|x| x as f32).collect();
    if rows.len() != values.len() || cols.len() != values.len() {
        return Err("row, col and data lengths differ".into());
    }
    if rows.iter().any(|&i| i < 0 || i as usize >= r)
        || cols.iter().any(|&j| j < 0 || j as usize >= c)
    {
        return Err(format!("an index outside the {r}×{c} matrix"));
    }
    Ok(SparseCoo {
        shape: (r, c),
        rows,
        cols,
        values,
    })
}
