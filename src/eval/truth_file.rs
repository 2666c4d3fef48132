//! True meshes kept beside a recording rather than in it: a numpy `.npz`
//! archive with `verts` (frames, vertices, 3) float32 or float64, metres,
//! world frame, and `timestamps_ns` (frames) int64, each frame's exposure
//! time (the layout of `../shared/recordings/pathtraced`).

use std::io::Read;
use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use nalgebra::Point3;

/// Frames of true vertices with their exposure times.
#[derive(Debug, Clone)]
pub struct TruthFile {
    /// Exposure time of each frame, ns.
    pub timestamps_ns: Vec<u64>,
    /// Vertices of each frame, metres, world frame.
    pub vertices: Vec<Vec<Point3<f32>>>,
}

/// Largest entry read from an archive (a 60-frame face region is 13 MB).
const MAX_ENTRY_BYTES: u64 = 1 << 30;

impl TruthFile {
    /// Reads `path`; errors name the file and the entry.
    pub fn read(path: &Path) -> Result<TruthFile> {
        let file =
            std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
        let mut archive = zip::ZipArchive::new(file)
            .with_context(|| format!("{}: not a numpy .npz archive", path.display()))?;
        let mut entry = |name: &str| -> Result<Npy> {
            let mut entry = archive
                .by_name(name)
                .with_context(|| format!("{}: no `{name}`", path.display()))?;
            ensure!(
                entry.size() <= MAX_ENTRY_BYTES,
                "{}: `{name}` is {} bytes, more than {MAX_ENTRY_BYTES}",
                path.display(),
                entry.size()
            );
            let mut bytes = Vec::with_capacity(entry.size() as usize);
            entry.read_to_end(&mut bytes)?;
            Npy::parse(&bytes).with_context(|| format!("{}: `{name}`", path.display()))
        };
        let vertices = entry("verts.npy")?;
        let timestamps = entry("timestamps_ns.npy")?;
        let [frames, count, 3] = vertices.shape[..] else {
            bail!(
                "{}: `verts` has shape {:?}, expected (frames, vertices, 3)",
                path.display(),
                vertices.shape
            );
        };
        ensure!(
            timestamps.shape == [frames],
            "{}: `timestamps_ns` has shape {:?}, expected ({frames})",
            path.display(),
            timestamps.shape
        );
        let values = vertices.floats()?;
        ensure!(
            values.iter().all(|v| v.is_finite()),
            "{}: `verts` holds non-finite values",
            path.display()
        );
        let timestamps_ns = timestamps
            .integers()?
            .into_iter()
            .map(|t| {
                u64::try_from(t)
                    .with_context(|| format!("{}: negative timestamp {t}", path.display()))
            })
            .collect::<Result<_>>()?;
        Ok(TruthFile {
            timestamps_ns,
            vertices: values
                .chunks_exact(count * 3)
                .map(|frame| {
                    frame
                        .chunks_exact(3)
                        .map(|p| Point3::new(p[0] as f32, p[1] as f32, p[2] as f32))
                        .collect()
                })
                .collect(),
        })
    }

    /// The frame exposed within `tolerance_ns` of `exposure_ns`, if any.
    pub fn at(&self, exposure_ns: u64, tolerance_ns: u64) -> Option<&[Point3<f32>]> {
        self.timestamps_ns
            .iter()
            .enumerate()
            .map(|(i, t)| (i, t.abs_diff(exposure_ns)))
            .filter(|&(_, d)| d <= tolerance_ns)
            .min_by_key(|&(_, d)| d)
            .map(|(i, _)| self.vertices[i].as_slice())
    }
}

/// One `.npy` array: little-endian, C order.
struct Npy {
    descr: String,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl Npy {
    fn parse(bytes: &[u8]) -> Result<Npy> {
        ensure!(
            bytes.starts_with(b"\x93NUMPY") && bytes.len() >= 10,
            "not a .npy array"
        );
        let (length, start) = match bytes[6] {
            1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
            2 | 3 if bytes.len() >= 12 => (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            ),
            version => bail!(".npy version {version} is not supported"),
        };
        let header = bytes
            .get(start..start + length)
            .context("the .npy header runs past the end")?;
        let header = std::str::from_utf8(header).context("the .npy header is not text")?;
        let field = |key: &str| -> Result<&str> {
            let at = header
                .find(&format!("'{key}':"))
                .with_context(|| format!("the .npy header has no `{key}`"))?;
            Ok(header[at + key.len() + 3..].trim_start())
        };
        ensure!(
            field("fortran_order")?.starts_with("False"),
            "Fortran-ordered arrays are not supported"
        );
        let descr = field("descr")?
            .trim_start_matches('\'')
            .split('\'')
            .next()
            .unwrap_or_default()
            .to_string();
        let shape_text = field("shape")?;
        let shape_text = &shape_text[1..shape_text
            .find(')')
            .context("the .npy shape is not closed")?];
        let shape = shape_text
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| {
                s.parse::<usize>()
                    .with_context(|| format!("the .npy shape has `{s}`"))
            })
            .collect::<Result<Vec<_>>>()?;
        let data = bytes[start + length..].to_vec();
        let npy = Npy { descr, shape, data };
        let expected = npy
            .shape
            .iter()
            .try_fold(npy.element_size()?, |n, &d| n.checked_mul(d))
            .context("the .npy shape overflows")?;
        ensure!(
            npy.data.len() == expected,
            "{} data bytes for shape {:?} of `{}`, expected {expected}",
            npy.data.len(),
            npy.shape,
            npy.descr
        );
        Ok(npy)
    }

    fn element_size(&self) -> Result<usize> {
        match self.descr.as_str() {
            "<f4" | "<i4" => Ok(4),
            "<f8" | "<i8" => Ok(8),
            other => {
                bail!("element type `{other}` is not supported (little-endian f4, f8, i4, i8)")
            }
        }
    }

    fn floats(&self) -> Result<Vec<f64>> {
        match self.descr.as_str() {
            "<f4" => Ok(self
                .data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64)
                .collect()),
            "<f8" => Ok(self
                .data
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
                .collect()),
            other => bail!("element type `{other}`, expected floats"),
        }
    }

    fn integers(&self) -> Result<Vec<i64>> {
        match self.descr.as_str() {
            "<i4" => Ok(self
                .data
                .chunks_exact(4)
                .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64)
                .collect()),
            "<i8" => Ok(self
                .data
                .chunks_exact(8)
                .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")))
                .collect()),
            other => bail!("element type `{other}`, expected integers"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
        let mut header =
            format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend((header.len() as u16).to_le_bytes());
        out.extend(header.as_bytes());
        out.extend(data);
        out
    }

    #[test]
    fn npy_arrays_parse_and_mismatched_sizes_are_named() {
        let floats: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let parsed = Npy::parse(&npy("<f4", "(1, 2, 3)", &floats)).unwrap();
        assert_eq!(parsed.shape, vec![1, 2, 3]);
        assert_eq!(parsed.floats().unwrap()[5], 6.0);
        let times = Npy::parse(&npy("<i8", "(1,)", &7i64.to_le_bytes())).unwrap();
        assert_eq!(times.integers().unwrap(), vec![7]);
        let short = Npy::parse(&npy("<f4", "(1, 2, 3)", &floats[..20]))
            .err()
            .unwrap();
        assert!(short.to_string().contains("expected 24"), "{short}");
        let unknown = Npy::parse(&npy("|u1", "(2,)", &[1, 2])).err().unwrap();
        assert!(unknown.to_string().contains("not supported"), "{unknown}");
    }

    #[test]
    fn the_shared_truth_file_reads() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/recordings/pathtraced/pathtraced-2001_gt.npz");
        let truth = TruthFile::read(&path).unwrap();
        assert_eq!(truth.vertices.len(), 12);
        assert_eq!(truth.vertices[0].len(), 9409);
        let first = truth.timestamps_ns[0];
        assert!(truth.at(first + 1_000, 2_000).is_some());
        assert!(truth.at(first + 10_000_000, 2_000).is_none());
    }
}
