//! Integration tests of the `nn` networks through the public API, against naive f64
//! references and central finite differences.

// The f64 references index several parallel lists by layer, which reads clearer than zips.
#![allow(clippy::needless_range_loop)]

/// Seeded arrays, finite differences and the f64 reference networks.
mod reference;

/// CT-graph / Minigrid MLP: mask and plain (multi-head) forms.
mod arch_mlp;

/// CW10 Gaussian actor-critic: both forms, the log-std clamp.
mod arch_cw;

/// ProcGen Nature CNN: both forms, concat of previous reward and action.
mod arch_cnn;

/// A whole train step: forward, PPO-style loss through the categorical head, backward,
/// clipping and an optimiser step.
mod train_step;
