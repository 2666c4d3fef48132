//! ARCHITECTURE.md's module table is the truth about the library's layers:
//! every module of `src/lib.rs` is listed, each file of a module imports
//! (`crate::…`) only the modules its row names, and those are all above it.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

mod common;

/// (module, the modules its row says it imports), in table order.
fn table() -> Vec<(String, BTreeSet<String>)> {
    let text = std::fs::read_to_string(common::repo_root().join("ARCHITECTURE.md")).unwrap();
    let start = text.find("| module | imports |").expect("the module table");
    text[start..]
        .lines()
        .skip(2)
        .take_while(|l| l.starts_with("| `"))
        .map(|line| {
            let cells: Vec<&str> = line.split('|').map(str::trim).collect();
            let module = cells[1].trim_matches('`').to_string();
            let imports = cells[2]
                .split(',')
                .map(str::trim)
                .filter(|m| !m.is_empty() && *m != "—")
                .map(str::to_string)
                .collect();
            (module, imports)
        })
        .collect()
}

fn library_modules() -> BTreeSet<String> {
    let lib = std::fs::read_to_string(common::repo_root().join("src/lib.rs")).unwrap();
    lib.lines()
        .filter_map(|l| l.strip_prefix("pub mod "))
        .map(|m| m.trim_end_matches(';').to_string())
        .collect()
}

fn rust_files(path: &Path, files: &mut Vec<PathBuf>) {
    if path.is_dir() {
        for entry in std::fs::read_dir(path).unwrap() {
            rust_files(&entry.unwrap().path(), files);
        }
    } else if path.is_file() && path.extension().is_some_and(|e| e == "rs") {
        files.push(path.to_path_buf());
    }
}

/// Top-level modules named by `crate::x` paths outside comments.
fn imported_modules(source: &str) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    for line in source.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(at) = rest.find("crate::") {
            let tail = &rest[at + "crate::".len()..];
            let name: String = tail
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() {
                found.insert(name);
            }
            rest = tail;
        }
    }
    found
}

#[test]
fn the_module_table_matches_the_imports() {
    let table = table();
    let listed: BTreeSet<String> = table.iter().map(|(m, _)| m.clone()).collect();
    assert_eq!(
        listed,
        library_modules(),
        "ARCHITECTURE.md's table and lib.rs list different modules"
    );
    let src = common::repo_root().join("src");
    for (position, (module, declared)) in table.iter().enumerate() {
        let above: BTreeSet<&String> = table[..position].iter().map(|(m, _)| m).collect();
        for name in declared {
            assert!(
                above.contains(name),
                "`{module}` is said to import `{name}`, which is not above it"
            );
        }
        let mut files = Vec::new();
        rust_files(&src.join(module), &mut files);
        rust_files(&src.join(format!("{module}.rs")), &mut files);
        assert!(!files.is_empty(), "no source of `{module}`");
        let mut imported = BTreeSet::new();
        for file in &files {
            let source = std::fs::read_to_string(file).unwrap();
            // Items of the crate root itself (`crate::error_report`) are no module.
            for name in imported_modules(&source).intersection(&listed) {
                let name = name.clone();
                if &name != module {
                    assert!(
                        declared.contains(&name),
                        "{} imports `{name}`, which `{module}`'s row does not name",
                        file.display()
                    );
                    imported.insert(name);
                }
            }
        }
        assert_eq!(
            &imported, declared,
            "`{module}`'s row names modules it does not import"
        );
    }
}

/// A file's module path (`src/model/refine/mod.rs` → model::refine).
fn module_path(src: &Path, file: &Path) -> Vec<String> {
    let relative = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = relative
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if parts.last().is_some_and(|p| p == "mod" || p == "lib") {
        parts.pop();
    }
    parts
}

/// The files a path names: the deepest file among its prefixes.
fn resolve(files: &BTreeSet<Vec<String>>, path: &[String]) -> Option<Vec<String>> {
    (1..=path.len())
        .rev()
        .map(|n| path[..n].to_vec())
        .find(|prefix| files.contains(prefix))
}

/// The files `source` (of module `module`) imports through `crate::` and
/// `super::` paths, `{…}` groups included; tests and a `mod.rs`'s own
/// re-exports (`pub use`) left out.
fn imported_files(
    files: &BTreeSet<Vec<String>>,
    module: &[String],
    is_mod_rs: bool,
    source: &str,
) -> BTreeSet<Vec<String>> {
    let code = source.split("#[cfg(test)]").next().unwrap_or("");
    // `super` of `a::b` is `a`, whether `b` is `a/b.rs` or `a/b/mod.rs`.
    let parent = module[..module.len().saturating_sub(1)].to_vec();
    let mut found = BTreeSet::new();
    for line in code.lines() {
        let line = line.split("//").next().unwrap_or("");
        if is_mod_rs && line.trim_start().starts_with("pub use") {
            continue;
        }
        for (root, base) in [("crate::", Vec::new()), ("super::", parent.clone())] {
            let mut rest = line;
            while let Some(at) = rest.find(root) {
                let preceded = rest[..at]
                    .chars()
                    .last()
                    .is_some_and(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':');
                let tail = &rest[at + root.len()..];
                rest = tail;
                if preceded {
                    continue;
                }
                let path: String = tail
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == ':')
                    .collect();
                let mut segments: Vec<String> = base.clone();
                segments.extend(
                    path.split("::")
                        .filter(|s| !s.is_empty())
                        .map(str::to_string),
                );
                let group = tail[path.len()..].strip_prefix('{').map(|g| {
                    g.split('}').next().unwrap_or("").split(',').map(|item| {
                        item.trim()
                            .split("::")
                            .next()
                            .unwrap_or("")
                            .split(' ')
                            .next()
                            .unwrap_or("")
                            .to_string()
                    })
                });
                let mut targets = vec![segments.clone()];
                if let Some(items) = group {
                    targets.extend(items.filter(|i| !i.is_empty() && i != "self").map(|i| {
                        let mut t = segments.clone();
                        t.push(i);
                        t
                    }));
                }
                for target in targets {
                    if let Some(file) = resolve(files, &target)
                        && file != module
                    {
                        found.insert(file);
                    }
                }
            }
        }
    }
    found
}

#[test]
fn no_file_of_the_library_imports_itself_in_a_cycle() {
    let src = common::repo_root().join("src");
    let mut paths = Vec::new();
    rust_files(&src, &mut paths);
    paths.retain(|p| {
        !p.starts_with(src.join("cli")) && p.file_name().is_some_and(|n| n != "main.rs")
    });
    let modules: BTreeSet<Vec<String>> = paths.iter().map(|p| module_path(&src, p)).collect();
    let edges: std::collections::BTreeMap<Vec<String>, BTreeSet<Vec<String>>> = paths
        .iter()
        .map(|p| {
            let module = module_path(&src, p);
            let is_mod_rs = p.file_name().is_some_and(|n| n == "mod.rs");
            let source = std::fs::read_to_string(p).unwrap();
            let imports = imported_files(&modules, &module, is_mod_rs, &source);
            (module, imports)
        })
        .collect();
    // Depth-first search; a file met again on the current path is a cycle.
    fn visit(
        file: &Vec<String>,
        edges: &std::collections::BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
        path: &mut Vec<Vec<String>>,
        done: &mut BTreeSet<Vec<String>>,
    ) {
        if done.contains(file) {
            return;
        }
        if let Some(at) = path.iter().position(|f| f == file) {
            let cycle: Vec<String> = path[at..].iter().map(|f| f.join("::")).collect();
            panic!("import cycle: {} → {}", cycle.join(" → "), file.join("::"));
        }
        path.push(file.clone());
        for next in edges.get(file).into_iter().flatten() {
            visit(next, edges, path, done);
        }
        path.pop();
        done.insert(file.clone());
    }
    let mut done = BTreeSet::new();
    for file in edges.keys() {
        visit(file, &edges, &mut Vec::new(), &mut done);
    }
    // The check sees real imports (it is not vacuous).
    assert!(
        edges[&vec!["model".to_string(), "tofu".to_string()]]
            .contains(&vec!["model".to_string(), "bundle".to_string()])
    );
}
