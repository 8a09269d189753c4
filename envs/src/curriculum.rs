//! Curricula: ordered task lists over environments (being written).
