//! Files written whole or not at all, and destinations checked before the
//! work that fills them: a full disk or a crash must leave the previous
//! file (or none), never half of one, and a folder that cannot take files
//! is told before the first frame set, not after it.

use std::fs::File;
use std::path::Path;

use anyhow::{Context, Result};

/// Writes `path` through a temporary file beside it, renamed over `path`
/// only once `write` succeeded: a full disk or a crash leaves the previous
/// file (or none), never half of one. `write` is given the temporary path.
pub fn write_atomically(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let name = path
        .file_name()
        .with_context(|| format!("{}: not a file path", path.display()))?;
    let temporary = path.with_file_name(format!(".{}.partial", name.to_string_lossy()));
    let written = write(&temporary).and_then(|()| {
        std::fs::rename(&temporary, path)
            .with_context(|| format!("renaming {} to {}", temporary.display(), path.display()))
    });
    if written.is_err() {
        let _ = std::fs::remove_file(&temporary);
    }
    written.with_context(|| format!("writing {}", path.display()))
}

/// Fails with the reason when files cannot be created in `dir` (checked by
/// creating and removing one): before the first frame set, not after it.
pub fn check_writable_dir(dir: &Path) -> Result<()> {
    let probe = dir.join(format!(".tofu-probe-{}", std::process::id()));
    File::create(&probe).with_context(|| format!("{}: cannot write files here", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// The folder a file at `path` goes to, checked writable.
pub fn check_writable_file(path: &Path) -> Result<()> {
    if path.is_dir() {
        anyhow::bail!("{}: is a folder, not a file", path.display());
    }
    let dir = match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        anyhow::bail!(
            "{}: the folder {} does not exist",
            path.display(),
            dir.display()
        );
    }
    check_writable_dir(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_leaves_the_previous_file_and_no_partial_one() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bundle.safetensors");
        write_atomically(&path, |t| Ok(std::fs::write(t, b"first")?)).unwrap();
        let failed = write_atomically(&path, |t| {
            std::fs::write(t, b"half")?;
            anyhow::bail!("disk full")
        });
        let message = format!("{:#}", failed.unwrap_err());
        assert!(
            message.contains("bundle.safetensors") && message.contains("disk full"),
            "{message}"
        );
        assert_eq!(std::fs::read(&path).unwrap(), b"first");
        assert!(!dir.path().join(".bundle.safetensors.partial").exists());
        write_atomically(&path, |t| Ok(std::fs::write(t, b"second")?)).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
    }

    #[test]
    fn a_missing_folder_or_a_folder_as_file_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nowhere/out.usda");
        let message = check_writable_file(&missing).unwrap_err().to_string();
        assert!(message.contains("does not exist"), "{message}");
        let message = check_writable_file(dir.path()).unwrap_err().to_string();
        assert!(message.contains("is a folder"), "{message}");
        assert!(check_writable_file(&dir.path().join("out.usda")).is_ok());
    }
}
