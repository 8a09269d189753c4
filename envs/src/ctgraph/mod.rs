//! (being ported)
pub mod vectors;
