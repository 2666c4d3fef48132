//! Mesh exports in the fixed topology, metres: an OBJ file per frame set
//! (positions, per-vertex UVs, triangles) and a USD ASCII point cache (one
//! mesh prim whose `points` are time-sampled, one sample per frame set),
//! which Blender, Maya and Houdini open.

use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::Result;
use nalgebra::Point3;

use crate::files::write_atomically;

/// The topology every export shares.
#[derive(Debug, Clone)]
pub struct ExportTopology {
    /// Triangles, counter-clockwise from outside.
    pub triangles: Vec<[u32; 3]>,
    /// One (u, v) per vertex (v up).
    pub uvs: Vec<[f32; 2]>,
}

/// Writes `frame_<index>.obj` into `dir`; returns its path.
pub fn write_obj_frame(
    dir: &Path,
    index: u64,
    topology: &ExportTopology,
    vertices: &[Point3<f32>],
) -> Result<PathBuf> {
    let path = dir.join(format!("frame_{index:06}.obj"));
    write_atomically(&path, |temporary| {
        let mut out = BufWriter::new(File::create(temporary)?);
        writeln!(out, "# tofu-rig frame set {index}, metres")?;
        for p in vertices {
            writeln!(out, "v {} {} {}", p.x, p.y, p.z)?;
        }
        for [u, v] in &topology.uvs {
            writeln!(out, "vt {u} {v}")?;
        }
        for [a, b, c] in &topology.triangles {
            let (a, b, c) = (a + 1, b + 1, c + 1);
            writeln!(out, "f {a}/{a} {b}/{b} {c}/{c}")?;
        }
        out.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        Ok(())
    })?;
    Ok(path)
}

/// A USD ASCII point cache being collected; written by [`UsdPointCache::write`].
pub struct UsdPointCache {
    topology: ExportTopology,
    fps: f64,
    /// (frame-set index, vertices).
    samples: Vec<(u64, Vec<Point3<f32>>)>,
}

impl UsdPointCache {
    /// An empty cache; time codes are frame-set indices at `fps`.
    pub fn new(topology: ExportTopology, fps: f64) -> UsdPointCache {
        UsdPointCache {
            topology,
            fps,
            samples: Vec::new(),
        }
    }

    /// Adds one frame set's vertices.
    pub fn push(&mut self, index: u64, vertices: &[Point3<f32>]) {
        self.samples.push((index, vertices.to_vec()));
    }

    /// Time samples collected.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether no sample was collected.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Writes the `.usda` file.
    pub fn write(&self, path: &Path) -> Result<()> {
        let points = |vertices: &[Point3<f32>]| {
            let mut s = String::from("[");
            for (i, p) in vertices.iter().enumerate() {
                if i > 0 {
                    s.push_str(", ");
                }
                let _ = write!(s, "({}, {}, {})", p.x, p.y, p.z);
            }
            s.push(']');
            s
        };
        let (start, end) = match (self.samples.first(), self.samples.last()) {
            (Some(first), Some(last)) => (first.0, last.0),
            _ => (0, 0),
        };
        let mut text = format!(
            "#usda 1.0\n(\n    defaultPrim = \"Face\"\n    metersPerUnit = 1\n    upAxis = \"Y\"\n    startTimeCode = {start}\n    endTimeCode = {end}\n    timeCodesPerSecond = {}\n)\n\ndef Mesh \"Face\"\n{{\n",
            self.fps
        );
        let counts = vec!["3"; self.topology.triangles.len()].join(", ");
        let indices: Vec<String> = self
            .topology
            .triangles
            .iter()
            .flatten()
            .map(u32::to_string)
            .collect();
        let _ = writeln!(text, "    int[] faceVertexCounts = [{counts}]");
        let _ = writeln!(
            text,
            "    int[] faceVertexIndices = [{}]",
            indices.join(", ")
        );
        let _ = writeln!(text, "    uniform token orientation = \"rightHanded\"");
        let _ = writeln!(text, "    uniform token subdivisionScheme = \"none\"");
        let uvs: Vec<String> = self
            .topology
            .uvs
            .iter()
            .map(|[u, v]| format!("({u}, {v})"))
            .collect();
        let _ = writeln!(
            text,
            "    texCoord2f[] primvars:st = [{}] (\n        interpolation = \"vertex\"\n    )",
            uvs.join(", ")
        );
        if let Some((_, first)) = self.samples.first() {
            let _ = writeln!(text, "    point3f[] points = {}", points(first));
        }
        text.push_str("    point3f[] points.timeSamples = {\n");
        for (index, vertices) in &self.samples {
            let _ = writeln!(text, "        {index}: {},", points(vertices));
        }
        text.push_str("    }\n}\n");
        write_atomically(path, |temporary| Ok(std::fs::write(temporary, &text)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> (ExportTopology, Vec<Point3<f32>>) {
        (
            ExportTopology {
                triangles: vec![[0, 1, 2], [0, 2, 3]],
                uvs: vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
            },
            vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(0.1, 0.0, 0.0),
                Point3::new(0.1, 0.1, 0.0),
                Point3::new(0.0, 0.125, 0.0),
            ],
        )
    }

    #[test]
    fn obj_round_trips_through_the_reader() {
        let (topology, vertices) = square();
        let dir = tempfile::tempdir().unwrap();
        let path = write_obj_frame(dir.path(), 7, &topology, &vertices).unwrap();
        assert!(path.ends_with("frame_000007.obj"));
        let obj = crate::mesh::read_obj(&path).unwrap();
        let read: Vec<[f32; 3]> = vertices.iter().map(|p| [p.x, p.y, p.z]).collect();
        assert_eq!(obj.positions, read);
        assert_eq!(obj.uvs, topology.uvs);
        let triangles: Vec<Vec<u32>> = obj.polygons.iter().map(|p| p.vertices.clone()).collect();
        assert_eq!(triangles, vec![vec![0, 1, 2], vec![0, 2, 3]]);
    }

    #[test]
    fn usda_has_one_time_sample_per_frame_set() {
        let (topology, vertices) = square();
        let mut cache = UsdPointCache::new(topology, 30.0);
        cache.push(3, &vertices);
        cache.push(4, &vertices);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("face.usda");
        cache.write(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.starts_with("#usda 1.0"));
        assert!(text.contains("startTimeCode = 3") && text.contains("endTimeCode = 4"));
        assert!(text.contains("faceVertexIndices = [0, 1, 2, 0, 2, 3]"));
        assert!(
            text.contains("        3: [(0, 0, 0), (0.1, 0, 0), (0.1, 0.1, 0), (0, 0.125, 0)],")
        );
        assert_eq!(text.matches("        4: [").count(), 1);
    }
}
