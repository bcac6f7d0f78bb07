//! Writing artefacts so that a failure never leaves a half-written file: every file goes to a
//! temporary file in its destination folder first and is renamed into place.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically (temporary file in the same folder, then rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut tmp = tempfile::NamedTempFile::new_in(dir)
        .with_context(|| format!("{}: cannot create a temporary file", dir.display()))?;
    tmp.write_all(bytes)
        .with_context(|| format!("{}: write failed", path.display()))?;
    // Temporary files are created owner-only; an artefact is an ordinary file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))
            .with_context(|| format!("{}: cannot set permissions", path.display()))?;
    }
    // A failed rename hands the temporary file back inside the error: drop it here, so that
    // it is deleted now and not left behind by a process that exits without unwinding.
    tmp.persist(path).map_err(|e| {
        let tempfile::PersistError { error, file } = e;
        drop(file);
        anyhow::Error::new(error).context(format!(
            "{}: cannot move the file into place",
            path.display()
        ))
    })?;
    Ok(())
}

/// Creates the output folder `dir` (and parents); errors if `dir` exists as a file.
pub fn ensure_dir(dir: &Path) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        anyhow::bail!("{}: exists and is not a folder", dir.display());
    }
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{}: cannot create the folder", dir.display()))
}

/// Checks, before any work, that `dir` can become an output folder: it is a folder or does
/// not exist, and its nearest existing ancestor is a folder.
pub fn check_out_dir(dir: &Path) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        anyhow::bail!("{}: exists and is not a folder", dir.display());
    }
    check_ancestor(dir)
}

/// Checks, before any work, that the files `names` (paths relative to `dir`) can be written
/// into the output folder `dir`: `dir` as [`check_out_dir`] checks it, no folder on the way
/// to a file is an existing regular file, no file is an existing folder, and the nearest
/// existing folder takes new files. A command calls it with every file it will write, so
/// that a bad `--out` fails before the work, not after it.
pub fn check_out_files<P: AsRef<Path>>(dir: &Path, names: &[P]) -> Result<()> {
    check_out_dir(dir)?;
    for name in names {
        let full = dir.join(name.as_ref());
        let mut on_the_way = dir.to_path_buf();
        let parts: Vec<_> = name.as_ref().components().collect();
        for part in &parts[..parts.len().saturating_sub(1)] {
            on_the_way.push(part);
            if on_the_way.exists() && !on_the_way.is_dir() {
                anyhow::bail!(
                    "{}: exists and is not a folder, so {} cannot be written",
                    on_the_way.display(),
                    full.display()
                );
            }
        }
        if full.is_dir() {
            anyhow::bail!("{}: is a folder, expected a file name", full.display());
        }
    }
    let mut existing = dir;
    while !existing.exists() {
        existing = parent_of(existing);
    }
    tempfile::Builder::new()
        .prefix(".pscm-probe-")
        .tempfile_in(existing)
        .map(drop)
        .with_context(|| format!("{}: cannot write into this folder", existing.display()))
}

/// A file of an output folder: its path relative to the folder, and its bytes.
pub type NamedBytes = (std::path::PathBuf, Vec<u8>);

/// Writes each `(dir, files)` as [`write_dir`] does; when one fails, the folders this call
/// created anew are removed again, so that a failure leaves none of the outputs behind.
pub fn write_dirs(outputs: &[(&Path, &[NamedBytes])]) -> Result<()> {
    let mut created: Vec<&Path> = Vec::new();
    for &(dir, files) in outputs {
        let new = !dir.exists();
        if let Err(e) = write_dir(dir, files) {
            for d in created {
                let _ = std::fs::remove_dir_all(d);
            }
            return Err(e);
        }
        if new {
            created.push(dir);
        }
    }
    Ok(())
}

/// Checks, before any work, that `path` can become an output file: it is not a folder, and
/// its folder exists.
pub fn check_out_file(path: &Path) -> Result<()> {
    if path.is_dir() {
        anyhow::bail!("{}: is a folder, expected a file name", path.display());
    }
    let parent = parent_of(path);
    if !parent.is_dir() {
        anyhow::bail!(
            "{}: the folder {} does not exist",
            path.display(),
            parent.display()
        );
    }
    Ok(())
}

fn parent_of(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

fn check_ancestor(path: &Path) -> Result<()> {
    let mut up = parent_of(path);
    loop {
        if up.exists() {
            if !up.is_dir() {
                anyhow::bail!(
                    "{}: cannot create it, {} is not a folder",
                    path.display(),
                    up.display()
                );
            }
            return Ok(());
        }
        match up.parent() {
            Some(p) if !p.as_os_str().is_empty() => up = p,
            _ => return Ok(()),
        }
    }
}

/// Writes `files` (paths relative to `dir`) so that a failure leaves nothing half-written:
/// a new folder is assembled under a temporary name beside it and renamed into place; into an
/// existing folder each file is written atomically.
pub fn write_dir(dir: &Path, files: &[(std::path::PathBuf, Vec<u8>)]) -> Result<()> {
    check_out_dir(dir)?;
    if dir.is_dir() {
        for (name, bytes) in files {
            let path = dir.join(name);
            if let Some(sub) = path.parent() {
                ensure_dir(sub)?;
            }
            write_atomic(&path, bytes)?;
        }
        return Ok(());
    }
    let parent = parent_of(dir);
    std::fs::create_dir_all(parent)
        .with_context(|| format!("{}: cannot create the folder", parent.display()))?;
    let tmp = tempfile::Builder::new()
        .prefix(".pscm-out-")
        .tempdir_in(parent)
        .with_context(|| format!("{}: cannot create a temporary folder", parent.display()))?;
    for (name, bytes) in files {
        let path = tmp.path().join(name);
        if let Some(sub) = path.parent() {
            std::fs::create_dir_all(sub)
                .with_context(|| format!("{}: cannot create the folder", sub.display()))?;
        }
        write_atomic(&path, bytes)?;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(0o755))
            .with_context(|| format!("{}: cannot set permissions", dir.display()))?;
    }
    let staged = tmp.keep();
    std::fs::rename(&staged, dir).map_err(|e| {
        let _ = std::fs::remove_dir_all(&staged);
        anyhow::anyhow!("{}: cannot move the folder into place: {e}", dir.display())
    })?;
    Ok(())
}

/// Ends a command that failed: quietly when its reader closed stdout (`… | head`), with the
/// status a shell gives a process ended by SIGPIPE (141); otherwise with the error's chain of
/// causes on stderr and status 1.
pub fn exit_with(e: &anyhow::Error) -> ! {
    let broken_pipe = e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    });
    if broken_pipe {
        std::process::exit(141);
    }
    eprintln!("error: {e:#}");
    std::process::exit(1);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_folder_appears_whole_and_an_existing_file_is_refused_first() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("a/b");
        let files = vec![
            ("x.txt".into(), b"x".to_vec()),
            ("sub/y.txt".into(), b"y".to_vec()),
        ];
        write_dir(&dir, &files).unwrap();
        assert_eq!(std::fs::read(dir.join("sub/y.txt")).unwrap(), b"y");
        // Into an existing folder: files replaced in place.
        write_dir(&dir, &[("x.txt".into(), b"z".to_vec())]).unwrap();
        assert_eq!(std::fs::read(dir.join("x.txt")).unwrap(), b"z");
        // A regular file where the folder should be.
        let file = root.path().join("f");
        std::fs::write(&file, b"").unwrap();
        assert!(check_out_dir(&file).is_err());
        assert!(check_out_dir(&file.join("under")).is_err());
        assert!(write_dir(&file, &files).is_err());
        assert!(check_out_file(root.path()).is_err());
        assert!(check_out_file(&root.path().join("missing/out.pscm")).is_err());
        check_out_file(&root.path().join("out.pscm")).unwrap();
        // Nothing but what was written: no temporary folders left behind.
        let names: Vec<_> = std::fs::read_dir(root.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }

    #[test]
    fn a_file_that_cannot_be_moved_into_place_leaves_no_temporary_file() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("out");
        std::fs::create_dir_all(dir.join("model.json")).unwrap();
        // The check says so before any work …
        let e = check_out_files(&dir, &["config.json", "model.json"]).unwrap_err();
        assert!(e.to_string().contains("model.json: is a folder"), "{e}");
        let e = check_out_files(&dir, &["model.json/x", "sub/y"]);
        assert!(e.is_ok(), "a folder on the way is fine: {e:?}");
        std::fs::write(dir.join("file"), b"").unwrap();
        let e = check_out_files(&dir, &["file/y.json"]).unwrap_err();
        assert!(e.to_string().contains("exists and is not a folder"), "{e}");
        std::fs::remove_file(dir.join("file")).unwrap();
        // … and a write that fails all the same (the rename onto a folder) cleans up.
        assert!(write_dir(&dir, &[("model.json".into(), b"{}".to_vec())]).is_err());
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["model.json"], "temporary files left: {names:?}");
    }

    #[test]
    fn a_failed_second_output_removes_the_first_new_one() {
        let root = tempfile::tempdir().unwrap();
        let (a, b) = (root.path().join("a"), root.path().join("b"));
        std::fs::create_dir_all(b.join("x")).unwrap();
        let fa = [("f".into(), b"1".to_vec())];
        let fb = [("x".into(), b"2".to_vec())];
        assert!(write_dirs(&[(&a, &fa[..]), (&b, &fb[..])]).is_err());
        assert!(!a.exists(), "the first, new folder is removed again");
        assert!(b.join("x").is_dir());
    }
}
