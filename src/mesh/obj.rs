//! Wavefront OBJ reading: positions, texture coordinates, polygons with their
//! materials. Enough for the face model's files (`v`, `vt`, `f`, `usemtl`);
//! normals and other statements are skipped.

use std::path::Path;

/// Polygon mesh as stored in an OBJ file (indices are 0-based).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ObjMesh {
    /// Vertex positions, in the file's unit.
    pub positions: Vec<[f32; 3]>,
    /// Texture coordinates (u right, v up, as OBJ stores them).
    pub uvs: Vec<[f32; 2]>,
    /// Polygons in file order.
    pub polygons: Vec<ObjPolygon>,
    /// Material names, indexed by [`ObjPolygon::material`].
    pub materials: Vec<String>,
}

/// One polygon of an OBJ mesh.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjPolygon {
    /// Position index per corner.
    pub vertices: Vec<u32>,
    /// Texture-coordinate index per corner (empty when the file gives none).
    pub uvs: Vec<u32>,
    /// Index into [`ObjMesh::materials`] (0 is the unnamed default material).
    pub material: u16,
}

/// Why an OBJ file cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ObjError {
    /// The file could not be read.
    #[error("{path}: cannot read: {source}")]
    Read {
        /// File path.
        path: String,
        /// I/O failure.
        source: std::io::Error,
    },
    /// A statement is malformed.
    #[error("{path}:{line}: {problem}")]
    Parse {
        /// File path.
        path: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        problem: String,
    },
}

/// Reads an OBJ file.
pub fn read_obj(path: &Path) -> Result<ObjMesh, ObjError> {
    let text = std::fs::read_to_string(path).map_err(|source| ObjError::Read {
        path: path.display().to_string(),
        source,
    })?;
    parse_obj(&text, &path.display().to_string())
}

/// Parses OBJ text; `origin` names it in errors.
pub fn parse_obj(text: &str, origin: &str) -> Result<ObjMesh, ObjError> {
    let mut mesh = ObjMesh {
        materials: vec![String::new()],
        ..ObjMesh::default()
    };
    let mut material = 0u16;
    for (index, line) in text.lines().enumerate() {
        let fail = |problem: String| ObjError::Parse {
            path: origin.to_string(),
            line: index + 1,
            problem,
        };
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => mesh.positions.push(numbers::<3>(words).map_err(fail)?),
            Some("vt") => mesh.uvs.push(numbers::<2>(words).map_err(fail)?),
            Some("f") => {
                let polygon = polygon(words, material, &mesh).map_err(fail)?;
                mesh.polygons.push(polygon);
            }
            Some("usemtl") => {
                let name = words.next().unwrap_or_default().to_string();
                material = match mesh.materials.iter().position(|m| *m == name) {
                    Some(existing) => existing as u16,
                    None => {
                        mesh.materials.push(name);
                        (mesh.materials.len() - 1) as u16
                    }
                };
            }
            _ => {}
        }
    }
    Ok(mesh)
}

fn numbers<'a, const N: usize>(words: impl Iterator<Item = &'a str>) -> Result<[f32; N], String> {
    let mut out = [0.0f32; N];
    let mut count = 0;
    for word in words.take(N) {
        out[count] = word
            .parse()
            .map_err(|_| format!("`{word}` is not a number"))?;
        if !out[count].is_finite() {
            return Err(format!("`{word}` is not finite"));
        }
        count += 1;
    }
    if count < N {
        return Err(format!("expected {N} numbers, got {count}"));
    }
    Ok(out)
}

fn polygon<'a>(
    words: impl Iterator<Item = &'a str>,
    material: u16,
    mesh: &ObjMesh,
) -> Result<ObjPolygon, String> {
    let mut vertices = Vec::with_capacity(4);
    let mut uvs = Vec::with_capacity(4);
    for corner in words {
        let mut parts = corner.split('/');
        let vertex = resolve(parts.next(), mesh.positions.len(), "vertex")?;
        vertices.push(vertex.ok_or_else(|| format!("corner `{corner}` has no vertex index"))?);
        if let Some(uv) = resolve(parts.next(), mesh.uvs.len(), "texture coordinate")? {
            uvs.push(uv);
        }
    }
    if vertices.len() < 3 {
        return Err(format!(
            "a face needs at least 3 corners, got {}",
            vertices.len()
        ));
    }
    if !uvs.is_empty() && uvs.len() != vertices.len() {
        return Err("texture coordinates given for some corners only".into());
    }
    Ok(ObjPolygon {
        vertices,
        uvs,
        material,
    })
}

/// Resolves a 1-based (or negative, relative) OBJ index against `count` items.
fn resolve(word: Option<&str>, count: usize, what: &str) -> Result<Option<u32>, String> {
    let Some(word) = word.filter(|w| !w.is_empty()) else {
        return Ok(None);
    };
    let index: i64 = word
        .parse()
        .map_err(|_| format!("`{word}` is not a {what} index"))?;
    let resolved = if index > 0 {
        index - 1
    } else {
        count as i64 + index
    };
    if index == 0 || resolved < 0 || resolved >= count as i64 {
        return Err(format!("{what} index {index} out of range (1..={count})"));
    }
    Ok(Some(resolved as u32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_quads_uvs_and_materials() {
        let text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n\
                    usemtl skin\nf 1/1 2/2 3/3 4/4\nusemtl eye\nf -4/1 -3/2 -2/3\n";
        let mesh = parse_obj(text, "t.obj").unwrap();
        assert_eq!(mesh.positions.len(), 4);
        assert_eq!(mesh.polygons[0].vertices, vec![0, 1, 2, 3]);
        assert_eq!(mesh.polygons[0].uvs, vec![0, 1, 2, 3]);
        assert_eq!(mesh.polygons[1].vertices, vec![0, 1, 2]);
        assert_eq!(mesh.materials[mesh.polygons[1].material as usize], "eye");
    }

    #[test]
    fn out_of_range_index_names_the_line() {
        let error = parse_obj("v 0 0 0\nf 1 2 3\n", "bad.obj").unwrap_err();
        assert_eq!(
            error.to_string(),
            "bad.obj:2: vertex index 2 out of range (1..=1)"
        );
    }
}
