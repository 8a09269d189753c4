//! Replaying golden test vectors produced with the original Python environments.
//!
//! Each family (`ctgraph_*`, `minigrid_*`, ...) has its own replay in the module of
//! its environment; this module finds the family of a file and collects the result
//! as a [`ReplayReport`] listing every mismatch with its location.

use std::fmt;
use std::path::Path;

use serde_json::Value;

use crate::EnvError;

/// One difference between a vector file and the port.
#[derive(Clone, Debug, PartialEq)]
pub struct Mismatch {
    /// Where in the file, e.g. `episodes[3].steps[5]`.
    pub location: String,
    /// Which field, e.g. `obs` or `reward`.
    pub field: String,
    pub expected: String,
    pub actual: String,
}

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} {}: expected {}, got {}",
            self.location, self.field, self.expected, self.actual
        )
    }
}

/// The outcome of replaying one file.
#[derive(Clone, Debug, Default)]
pub struct ReplayReport {
    pub family: String,
    /// Number of individual comparisons made.
    pub checks: usize,
    pub mismatches: Vec<Mismatch>,
}

impl ReplayReport {
    pub fn new(family: &str) -> Self {
        ReplayReport {
            family: family.to_owned(),
            ..Default::default()
        }
    }

    /// Records one comparison; a difference becomes a [`Mismatch`].
    pub fn check<T: PartialEq + fmt::Debug>(
        &mut self,
        location: impl FnOnce() -> String,
        field: &str,
        expected: T,
        actual: T,
    ) -> bool {
        self.checks += 1;
        let ok = expected == actual;
        if !ok {
            self.mismatches.push(Mismatch {
                location: location(),
                field: field.to_owned(),
                expected: format!("{expected:?}"),
                actual: format!("{actual:?}"),
            });
        }
        ok
    }

    pub fn passed(&self) -> bool {
        self.mismatches.is_empty() && self.checks > 0
    }
}

/// The vector families this crate can replay, by file-name prefix.
pub const FAMILIES: &[&str] = &["ctgraph_", "minigrid_", "procgen_", "metaworld_"];

/// Reads and parses a vector file.
pub fn load(path: &Path) -> Result<Value, EnvError> {
    let text = std::fs::read_to_string(path).map_err(|source| EnvError::Io {
        path: path.display().to_string(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| EnvError::Vector {
        path: path.display().to_string(),
        message: format!("not valid JSON: {e}"),
    })
}

/// Replays `path`, choosing the family from the file name.
pub fn replay(path: &Path) -> Result<ReplayReport, EnvError> {
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or_default();
    let family = FAMILIES
        .iter()
        .find(|f| name.starts_with(*f))
        .ok_or_else(|| EnvError::Vector {
            path: path.display().to_string(),
            message: format!(
                "unknown vector family for `{name}`; replayable families: {}",
                FAMILIES
                    .iter()
                    .map(|f| format!("{f}*.json"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        })?;
    let value = load(path)?;
    let report = match *family {
        "ctgraph_" => crate::ctgraph::vectors::replay(&value),
        "minigrid_" => crate::minigrid::vectors::replay(&value),
        "procgen_" => crate::procgen::vectors::replay(&value),
        "metaworld_" => crate::metaworld::vectors::replay(&value),
        _ => unreachable!("FAMILIES and this match list the same prefixes"),
    };
    report.map_err(|message| EnvError::Vector {
        path: path.display().to_string(),
        message,
    })
}
