//! Environments by name (being written).
