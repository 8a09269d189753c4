//! Pictures of environment states.

use std::io::BufWriter;
use std::path::Path;

use crate::EnvError;

/// An RGB image, row-major, 3 bytes per pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Image {
    pub fn new(width: usize, height: usize) -> Self {
        Image {
            width,
            height,
            rgb: vec![0; width * height * 3],
        }
    }

    /// A grey image from `[row][col]` intensities.
    pub fn from_gray(width: usize, height: usize, gray: &[u8]) -> Self {
        assert_eq!(gray.len(), width * height);
        Image {
            width,
            height,
            rgb: gray.iter().flat_map(|&g| [g, g, g]).collect(),
        }
    }

    pub fn set(&mut self, row: usize, col: usize, rgb: [u8; 3]) {
        let i = (row * self.width + col) * 3;
        self.rgb[i..i + 3].copy_from_slice(&rgb);
    }

    /// Nearest-neighbour upscaling, so that 12×12 observations are visible.
    pub fn upscale(&self, factor: usize) -> Image {
        let mut out = Image::new(self.width * factor, self.height * factor);
        for r in 0..out.height {
            for c in 0..out.width {
                let i = ((r / factor) * self.width + c / factor) * 3;
                let px = [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]];
                out.set(r, c, px);
            }
        }
        out
    }

    pub fn write_png(&self, path: &Path) -> Result<(), EnvError> {
        let io = |source| EnvError::Io {
            path: path.display().to_string(),
            source,
        };
        let file = std::fs::File::create(path).map_err(io)?;
        let mut encoder =
            png::Encoder::new(BufWriter::new(file), self.width as u32, self.height as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder
            .write_header()
            .map_err(|e| io(std::io::Error::other(e)))?;
        writer
            .write_image_data(&self.rgb)
            .map_err(|e| io(std::io::Error::other(e)))?;
        Ok(())
    }
}

/// `frames` as an animated PNG (APNG: browsers and most image viewers play it, others show
/// the first frame), `delay_ms` apart, looping. Every frame must have the first one's size.
pub fn write_apng(frames: &[Image], delay_ms: u16, path: &Path) -> Result<(), EnvError> {
    let io = |source| EnvError::Io {
        path: path.display().to_string(),
        source,
    };
    let other = |e: png::EncodingError| io(std::io::Error::other(e));
    let Some(first) = frames.first() else {
        return Err(io(std::io::Error::other("no frames to write")));
    };
    if let Some(k) = frames
        .iter()
        .position(|f| (f.width, f.height) != (first.width, first.height))
    {
        return Err(io(std::io::Error::other(format!(
            "frame {k} is {}x{}, the first {}x{}",
            frames[k].width, frames[k].height, first.width, first.height
        ))));
    }
    let file = std::fs::File::create(path).map_err(io)?;
    let mut encoder = png::Encoder::new(
        BufWriter::new(file),
        first.width as u32,
        first.height as u32,
    );
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder
        .set_animated(frames.len() as u32, 0)
        .map_err(other)?;
    encoder.set_frame_delay(delay_ms, 1000).map_err(other)?;
    let mut writer = encoder.write_header().map_err(other)?;
    for frame in frames {
        writer.write_image_data(&frame.rgb).map_err(other)?;
    }
    writer.finish().map_err(other)?;
    Ok(())
}

/// Frames of an environment as it goes, for [`write_apng`]: each render enlarged by one
/// whole factor (fixed at the first frame) up to `size` pixels on its longer side, at most
/// `max_frames` kept.
#[derive(Debug)]
pub struct Recorder {
    size: usize,
    max_frames: usize,
    factor: Option<usize>,
    frames: Vec<Image>,
}

impl Recorder {
    pub fn new(size: usize, max_frames: usize) -> Self {
        Recorder {
            size,
            max_frames,
            factor: None,
            frames: Vec::new(),
        }
    }

    /// Renders `env` now (nothing once `max_frames` are kept).
    pub fn record(&mut self, env: &dyn crate::Env) {
        if self.frames.len() < self.max_frames {
            let img = env.render_rgb();
            let size = self.size;
            let k = *self
                .factor
                .get_or_insert_with(|| (size / img.width.max(img.height)).max(1));
            self.frames.push(img.upscale(k));
        }
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The frames as an APNG, `delay_ms` apart.
    pub fn write(&self, delay_ms: u16, path: &Path) -> Result<(), EnvError> {
        write_apng(&self.frames, delay_ms, path)
    }
}

#[cfg(test)]
mod apng_tests {
    use super::*;

    #[test]
    fn an_animation_has_every_frame_and_refuses_mixed_sizes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.png");
        let frames: Vec<Image> = (0..3u8)
            .map(|k| {
                let mut img = Image::new(4, 2);
                img.set(1, k as usize, [255, k, 0]);
                img
            })
            .collect();
        write_apng(&frames, 100, &path).unwrap();
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let control = reader.info().animation_control().copied().unwrap();
        assert_eq!(control.num_frames, 3);
        let mut buf = vec![0; reader.output_buffer_size()];
        for k in 0..3u8 {
            reader.next_frame(&mut buf).unwrap();
            let px = (4 + k as usize) * 3;
            assert_eq!(&buf[px..px + 3], &[255, k, 0], "frame {k}");
        }
        let mixed = [Image::new(4, 2), Image::new(2, 4)];
        assert!(write_apng(&mixed, 100, &path).is_err());
        assert!(write_apng(&[], 100, &path).is_err());
    }
}
