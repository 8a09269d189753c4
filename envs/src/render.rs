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
