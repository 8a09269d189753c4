//! Pictures of a CT-graph state: ASCII for terminals, grey RGB for PNGs.

use std::fmt::Write;

use super::config::StateType;
use super::env::CtGraph;
use super::images::SIDE;
use crate::render::Image;

/// Intensity ramp, dark to bright.
const SHADES: &[u8] = b" .:-=+*#%@";

/// State type, node and task, then the observation as ASCII shades.
pub(crate) fn ascii(env: &CtGraph) -> String {
    let l = env.layout();
    let mut out = String::new();
    let k = env.decisions_taken();
    let state = env.state_type();
    let _ = writeln!(
        out,
        "CT-graph d{} b{}  high-reward path {:?}",
        l.depth,
        l.branch,
        env.high_reward_path()
    );
    let node = match state {
        StateType::Home | StateType::Crash => String::new(),
        _ => format!("  decisions taken {k}"),
    };
    let _ = writeln!(
        out,
        "state {} (type {}){node}  image #{}",
        state.name(),
        state.code(),
        env.image_index()
    );
    let image = env.image();
    let width = if l.one_d { image.len() } else { SIDE };
    for row in image.chunks(width) {
        let line: String = row
            .iter()
            .map(|&v| char::from(SHADES[usize::from(v) * SHADES.len() / 256]))
            .collect();
        let _ = writeln!(out, "|{line}|");
    }
    out
}

/// The current observation as a grey image (12×12, or one row in 1-D mode).
pub(crate) fn rgb(env: &CtGraph) -> Image {
    let image = env.image();
    if env.layout().one_d {
        Image::from_gray(image.len(), 1, image)
    } else {
        Image::from_gray(SIDE, SIDE, image)
    }
}
