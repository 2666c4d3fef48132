//! The reference release formats, read without torch, scipy or psbody:
//! tiny files written by `tools/write_reference_format.py --samples` (real
//! Python pickles of the stand-in objects at the real module paths). The
//! full-size conversion of fixture A is checked by `.ci/run` (write →
//! `tofu convert-reference` → `tofu parity --bundle`).

use std::path::{Path, PathBuf};

use tofu_rig::reference::convert::{ReferenceError, SparseCoo, read_resampling, read_state_dict};

fn sample(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/reference-format")
        .join(name)
}

#[test]
fn state_dict_from_a_torch_archive() {
    let state = read_state_dict(&sample("sample_state.pth.tar")).unwrap();
    let weight = state.tensors["layer.weight"].to_vec2::<f32>().unwrap();
    assert_eq!(weight, vec![vec![0.0, 1.0, 2.0], vec![3.0, 4.0, 5.0]]);
    // A strided view of the same storage comes out row-major.
    let transposed = state.tensors["layer.weight_t"].to_vec2::<f32>().unwrap();
    assert_eq!(
        transposed,
        vec![vec![0.0, 3.0], vec![1.0, 4.0], vec![2.0, 5.0]]
    );
    assert_eq!(
        state.skipped,
        vec!["layer.bn.num_batches_tracked".to_string()]
    );
    assert_eq!(
        state.sparse["mr.U_0"],
        SparseCoo {
            shape: (2, 4),
            rows: vec![0, 1, 1],
            cols: vec![3, 0, 2],
            values: vec![0.5, 1.0, -2.0],
        }
    );
}

#[test]
fn resampling_pickle_in_protocols_2_and_4() {
    for name in ["sample_resampling_p2.pkl", "sample_resampling_p4.pkl"] {
        let arrays = read_resampling(&sample(name)).unwrap();
        assert_eq!(arrays.vertex_counts, vec![4, 3], "{name}");
        // Fortran-ordered faces are read in row order.
        assert_eq!(arrays.faces[0], vec![0, 1, 2, 0, 2, 3], "{name}");
        assert_eq!(arrays.faces[1], vec![0, 1, 2], "{name}");
        // Big-endian UVs.
        assert_eq!(arrays.uvs[1], vec![0.0, 0.0, 1.0, 0.0, 1.0, 1.0], "{name}");
        let hierarchy = arrays.hierarchy().unwrap();
        let u = &hierarchy.upsampling[0];
        assert_eq!(u.shape, (4, 6), "{name}");
        // Sorted by (row, column): row 3 holds columns 0, 2, 5.
        assert_eq!(u.rows, vec![0, 1, 2, 3, 3, 3], "{name}");
        assert_eq!(u.cols, vec![0, 1, 2, 0, 2, 5], "{name}");
        assert_eq!(u.values, vec![1.0, 1.0, 1.0, 0.5, 0.5, 0.25], "{name}");
    }
}

#[test]
fn unreadable_files_name_the_file_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let not_zip = dir.path().join("legacy.pth.tar");
    std::fs::write(&not_zip, b"\x80\x02\x8a\x0al\xfc\x9cF\xf9 j\xa8P\x19.").unwrap();
    let error = read_state_dict(&not_zip).unwrap_err();
    assert!(error.path().ends_with("legacy.pth.tar"));
    assert!(
        matches!(error, ReferenceError::NotAnArchive { .. }),
        "{error}"
    );
    assert!(error.to_string().contains("torch < 1.6"), "{error}");

    let truncated = dir.path().join("truncated.pkl");
    let bytes = std::fs::read(sample("sample_resampling_p4.pkl")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let error = read_resampling(&truncated).unwrap_err();
    assert!(error.to_string().contains("truncated.pkl"), "{error}");

    assert!(read_resampling(&dir.path().join("missing.pkl")).is_err());
}
