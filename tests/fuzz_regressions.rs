//! Every fuzz seed and every reproducer the fuzzers found
//! (`fuzz/seeds/<target>`, `fuzz/artifacts/<target>`) goes through its
//! target's harness without a panic.

mod common;

#[path = "../fuzz/harness.rs"]
mod harness;

fn inputs(target: &str) -> Vec<std::path::PathBuf> {
    let mut files = Vec::new();
    for folder in ["fuzz/seeds", "fuzz/artifacts"] {
        let dir = common::repo_root().join(folder).join(target);
        if let Ok(entries) = std::fs::read_dir(&dir) {
            files.extend(entries.filter_map(|e| e.ok().map(|e| e.path())));
        }
    }
    files.sort();
    files
}

fn replay(target: &str, run: fn(&[u8])) {
    let files = inputs(target);
    assert!(!files.is_empty(), "no seeds for {target}");
    for file in files {
        let data = std::fs::read(&file).expect("readable input");
        eprintln!("{}", file.display());
        run(&data);
    }
}

#[test]
fn mcap_ingest_inputs() {
    replay("mcap_ingest", harness::mcap_ingest);
}

#[test]
fn rig_file_inputs() {
    replay("rig_files", harness::rig_files);
}

#[test]
fn model_bundle_inputs() {
    replay("model_bundle", harness::model_bundle);
}
