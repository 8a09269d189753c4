//! System tests for maskrl. Nothing depends on this crate.
//!
//! `tests/architecture.rs` reads every workspace manifest and fails on a
//! dependency edge that ARCHITECTURE.md's code map forbids.

use std::path::{Path, PathBuf};

/// The workspace root.
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ lives one level below the workspace root")
        .to_path_buf()
}
