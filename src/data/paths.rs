//! Keeping reads inside the dataset: every path the metadata names (the `data_path` and
//! `video_path` templates of info.json, the `path` of an image cell) is checked twice.
//!
//! 1. As written: relative, with no `..`, root or drive component (`../x`, `/etc/x` and
//!    `a/../../x` are refused naming the file and the value).
//! 2. Where it lands: the file is resolved (symlinks followed, `canonicalize`) and must lie in
//!    the dataset root, itself resolved (so a root that is a symlink works), or, when the root is
//!    a Hugging Face hub snapshot (`…/datasets--org--name/snapshots/<rev>/…`), in that
//!    repository's `blobs/` folder, where the hub client's symlinks point.
//!
//! A symlink inside the dataset that leaves it for anywhere else is refused; link the whole
//! dataset folder instead (docs/dataset.md).

use std::path::{Component, Path, PathBuf};

use super::error::DataError;

/// The folders a dataset's files may resolve into.
#[derive(Debug, Clone)]
pub(crate) struct Containment {
    /// The dataset root, canonicalised.
    root: PathBuf,
    /// `<repo>/blobs` when the root sits in a Hugging Face hub snapshot.
    hf_blobs: Option<PathBuf>,
}

impl Containment {
    /// The containment of the dataset at `root` (which must exist).
    pub(crate) fn new(root: &Path) -> Result<Self, DataError> {
        let canon = root.canonicalize().map_err(|e| DataError::io(root, e))?;
        let hf_blobs = canon
            .ancestors()
            .find(|a| a.file_name().is_some_and(|n| n == "snapshots"))
            .and_then(Path::parent)
            .map(|repo| repo.join("blobs"))
            .filter(|b| b.is_dir())
            .and_then(|b| b.canonicalize().ok());
        Ok(Self {
            root: canon,
            hf_blobs,
        })
    }

    /// `root.join(rel)` after checking that `rel` (named by `source` as `what`) stays in the
    /// dataset both as written and once symlinks are resolved. A file that does not exist is
    /// returned unresolved, for the caller's "cannot read" error.
    pub(crate) fn resolve(
        &self,
        root: &Path,
        rel: &Path,
        source: &Path,
        what: &str,
    ) -> Result<PathBuf, DataError> {
        check_relative(rel, source, what)?;
        let joined = root.join(rel);
        let Ok(real) = joined.canonicalize() else {
            return Ok(joined);
        };
        let inside = real.starts_with(&self.root)
            || self.hf_blobs.as_ref().is_some_and(|b| real.starts_with(b));
        if !inside {
            return Err(DataError::invalid(
                source,
                format!(
                    "{what} {} resolves to {}, outside the dataset folder {}{}; a symlink inside \
                     a dataset may only point within it (or into the Hugging Face cache's \
                     blobs/); copy the file in, or symlink the whole dataset folder instead",
                    rel.display(),
                    real.display(),
                    self.root.display(),
                    self.hf_blobs
                        .as_ref()
                        .map(|b| format!(" (or {})", b.display()))
                        .unwrap_or_default()
                ),
            ));
        }
        Ok(joined)
    }
}

/// Refuse a metadata path that is absolute or climbs out with `..`.
pub(crate) fn check_relative(rel: &Path, source: &Path, what: &str) -> Result<(), DataError> {
    let escapes = rel.as_os_str().is_empty()
        || rel
            .components()
            .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir));
    if escapes {
        return Err(DataError::invalid(
            source,
            format!(
                "{what} {:?} is not a path inside the dataset (it is empty, absolute or uses \
                 `..`); paths in a dataset's metadata must be relative to its root, e.g. \
                 data/chunk-000/file-000.parquet",
                rel.display().to_string()
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_paths_pass_and_escapes_are_refused() {
        let src = Path::new("meta/info.json");
        for ok in ["data/chunk-000/file-000.parquet", "./videos/a.mp4", "a"] {
            check_relative(Path::new(ok), src, "data_path").unwrap();
        }
        for bad in ["", "/etc/passwd", "../x", "data/../../x", "data/.."] {
            let e = check_relative(Path::new(bad), src, "data_path").unwrap_err();
            let msg = e.to_string();
            assert!(
                msg.contains("meta/info.json") && msg.contains("data_path"),
                "{msg}"
            );
        }
    }

    #[cfg(unix)]
    #[test]
    fn symlinks_resolve_inside_root_or_hf_blobs_only() {
        use std::os::unix::fs::symlink;
        let t = tempfile::tempdir().unwrap();
        // A Hugging Face hub cache layout: snapshots/<rev>/f -> ../../blobs/<hash>.
        let repo = t.path().join("datasets--o--n");
        let snap = repo.join("snapshots/abc");
        std::fs::create_dir_all(snap.join("data")).unwrap();
        std::fs::create_dir_all(repo.join("blobs")).unwrap();
        std::fs::write(repo.join("blobs/h1"), b"x").unwrap();
        symlink("../../../blobs/h1", snap.join("data/f.parquet")).unwrap();
        let outside = t.path().join("secret");
        std::fs::write(&outside, b"s").unwrap();
        symlink(&outside, snap.join("data/evil.parquet")).unwrap();
        // The dataset reached through a symlinked folder.
        let link = t.path().join("link");
        symlink(&snap, &link).unwrap();

        let src = Path::new("info.json");
        for root in [&snap, &link] {
            let c = Containment::new(root).unwrap();
            let p = c
                .resolve(root, Path::new("data/f.parquet"), src, "data_path")
                .unwrap();
            assert_eq!(std::fs::read(p).unwrap(), b"x");
            let e = c
                .resolve(root, Path::new("data/evil.parquet"), src, "data_path")
                .unwrap_err()
                .to_string();
            assert!(e.contains("outside the dataset folder"), "{e}");
            // A missing file is left to the caller's read error.
            c.resolve(root, Path::new("data/none"), src, "data_path")
                .unwrap();
        }
        // Outside a hub snapshot, blobs/ is not special.
        let plain = t.path().join("plain");
        std::fs::create_dir_all(&plain).unwrap();
        symlink(repo.join("blobs/h1"), plain.join("f")).unwrap();
        let c = Containment::new(&plain).unwrap();
        assert!(c.resolve(&plain, Path::new("f"), src, "path").is_err());
    }
}
