//! Golden-vector discovery, shared by every crate's golden tests.
//!
//! The rule (DEVELOPERS.md): read *every* file of a family (`ctgraph_*`,
//! `vtrace_*`, ...) found in `$MASKRL_VECTORS`, else in the project's own copy,
//! `vectors/` at the workspace root, so a fresh clone tests exactness. A family
//! with no file there fails its tests instead of passing silently.

use std::path::{Path, PathBuf};

/// The vectors directory: `$MASKRL_VECTORS` when set, else the project's `vectors/`.
pub fn vectors_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("MASKRL_VECTORS") {
        Some(d) => PathBuf::from(d),
        None => workspace_root().join("vectors"),
    };
    dir.is_dir().then_some(dir)
}

/// The workspace root (the directory holding the top-level `Cargo.toml`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("testkit lives one level below the workspace root")
        .to_path_buf()
}

/// All `<prefix>*.json` files of the vectors directory, sorted by name.
///
/// Panics when the directory is missing (`$MASKRL_VECTORS` naming nothing, or a checkout
/// without `vectors/`) or holds no file of the family: a family whose files vanished must
/// not pass silently.
pub fn family_files(prefix: &str) -> Vec<PathBuf> {
    let dir = vectors_dir().unwrap_or_else(|| {
        panic!(
            "no vectors directory for `{prefix}*`: $MASKRL_VECTORS is not a directory, or \
             the checkout has no vectors/"
        )
    });
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", dir.display()))
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(prefix) && n.ends_with(".json"))
        })
        .collect();
    files.sort();
    assert!(
        !files.is_empty(),
        "vectors directory {} has no `{prefix}*.json` file",
        dir.display()
    );
    files
}
