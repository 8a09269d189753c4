//! Running the `maskrl` binary from the CLI tests.

use std::process::{Command, Output};

/// Runs `maskrl ARGS` with warnings-only logging and waits for it.
pub fn maskrl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_maskrl"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run maskrl")
}

/// Stdout then stderr, for assertions and failure messages.
pub fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}
