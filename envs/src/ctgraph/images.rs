//! The CT-graph image dataset (`CTgraph_images.py`) and skimage's `rotate`.
//!
//! 2-D mode (SPEC §6.1 "Image dataset"): for every image, one numpy stream draws a
//! 4×4 pattern over {0, 1, 2} (`randint(0, 3, 16)`) and an angle (`randint(0, 359)`);
//! the pattern is upscaled ×3 (`np.kron`) to 12×12, scaled by `high_value / 2`,
//! rotated with `skimage.transform.rotate` and cast to uint8 by truncation.
//! 1-D mode: image i is a one-hot column of `nr_of_images + 1` rows with `high_value`
//! at row i, and draws nothing.

use super::mt19937::Mt19937;

/// Side of a 2-D CT-graph image.
pub const SIDE: usize = 12;
/// Pixels of a 2-D CT-graph image.
pub const PIXELS: usize = SIDE * SIDE;

/// One generated 2-D image with its generation intermediates (VECTORS §1.4).
#[derive(Clone, Debug, PartialEq)]
pub struct GeneratedImage {
    /// `randint(0, 3, 16)`, row-major 4×4.
    pub pattern4x4: [u8; 16],
    /// `randint(0, 359)`, in degrees.
    pub angle_deg: u32,
    /// The value of pattern levels 0, 1, 2 after scaling: `level · high_value / 2`.
    pub pre_rotation_values: [f64; 3],
    /// skimage's float64 output before the uint8 cast, `[row][col]` row-major.
    pub image_float_rotated: [f64; PIXELS],
    /// `image_float_rotated` truncated toward zero.
    pub image_u8: [u8; PIXELS],
}

/// Draws and renders one 2-D image from `rng`, exactly as `compute_random_set`.
/// `high_value` is `254 − noise_on_images_on_read`.
pub fn generate_image(rng: &mut Mt19937, high_value: i64) -> GeneratedImage {
    let mut pattern4x4 = [0u8; 16];
    for p in &mut pattern4x4 {
        *p = rng.bounded(0, 2) as u8;
    }
    let angle_deg = rng.bounded(0, 358) as u32;
    // `np.kron(small, ones) * high_value / 2`: the product first, then the halving.
    let level = |l: u8| f64::from(l) * high_value as f64 / 2.0;
    let pre_rotation_values = [level(0), level(1), level(2)];
    let mut upscaled = [0.0f64; PIXELS];
    for (i, v) in upscaled.iter_mut().enumerate() {
        let (r, c) = (i / SIDE, i % SIDE);
        *v = pre_rotation_values[usize::from(pattern4x4[(r / 3) * 4 + c / 3])];
    }
    let mut image_float_rotated = [0.0f64; PIXELS];
    rotate(&upscaled, SIDE, SIDE, f64::from(angle_deg), &mut image_float_rotated);
    let mut image_u8 = [0u8; PIXELS];
    for (u, &f) in image_u8.iter_mut().zip(&image_float_rotated) {
        *u = f as u8;
    }
    GeneratedImage {
        pattern4x4,
        angle_deg,
        pre_rotation_values,
        image_float_rotated,
        image_u8,
    }
}

/// Generates the `nr_of_images` 2-D images of `CTgraph_images` for image seed `seed`
/// and returns them with the image stream, positioned where the env's reads start.
pub fn generate_dataset(seed: u32, nr_of_images: usize, noise: i64) -> (Vec<GeneratedImage>, Mt19937) {
    let mut rng = Mt19937::new(seed);
    let images = (0..nr_of_images)
        .map(|_| generate_image(&mut rng, 254 - noise))
        .collect();
    (images, rng)
}

/// The 2-D dataset as uint8 images (noise-free configs, `high_value = 254`).
///
/// `image_dataset(1, 66)` is the table of SPEC §6.1; shorter datasets of the same seed
/// are its prefixes.
pub fn image_dataset(seed: u32, nr_of_images: usize) -> Vec<[u8; PIXELS]> {
    generate_dataset(seed, nr_of_images, 0)
        .0
        .into_iter()
        .map(|g| g.image_u8)
        .collect()
}

/// `skimage.transform.rotate(image, angle_deg)` with skimage ≥ 0.19 defaults
/// (`order = 1`, `mode = 'constant'`, `cval = 0`, `clip = True`, no resize) for a
/// float64 `rows × cols` image, written into `out`.
///
/// ```text
/// H = T(+ctr)·R(θ)·T(−ctr), ctr = (cols/2 − 0.5, rows/2 − 0.5)     (numpy matmul: FMA)
/// (sx, sy) = H·(x, r, 1)                                             (plain mul/add)
/// out = (1−dr)·[(1−dc)P(r0,c0) + dc·P(r0,c1)] + dr·[(1−dc)P(r1,c0) + dc·P(r1,c1)]
/// ```
/// followed by skimage's `_clip_warp_output` (clip to the input's [min, max], except
/// that pixels equal to cval stay cval when cval lies outside that range).
pub fn rotate(image: &[f64], rows: usize, cols: usize, angle_deg: f64, out: &mut [f64]) {
    debug_assert_eq!(image.len(), rows * cols);
    debug_assert_eq!(out.len(), rows * cols);
    let cx = cols as f64 / 2.0 - 0.5;
    let cy = rows as f64 / 2.0 - 0.5;
    // np.deg2rad multiplies by the constant π/180.
    let theta = angle_deg * (std::f64::consts::PI / 180.0);
    let (s, c) = (theta.sin(), theta.cos());
    // The composition as numpy's BLAS matmul rounds it (one FMA per accumulation);
    // plain arithmetic differs in the last bit of some pixels (SPEC §6.1 FMA note).
    let h = [
        [c, -s, (-s).mul_add(-cy, c * -cx) + cx],
        [s, c, c.mul_add(-cy, s * -cx) + cy],
    ];
    let pixel = |r: f64, col: f64| -> f64 {
        if r < 0.0 || col < 0.0 || r >= rows as f64 || col >= cols as f64 {
            0.0
        } else {
            image[r as usize * cols + col as usize]
        }
    };
    for r in 0..rows {
        for x in 0..cols {
            let (xf, rf) = (x as f64, r as f64);
            let sx = (h[0][0] * xf + h[0][1] * rf) + h[0][2];
            let sy = (h[1][0] * xf + h[1][1] * rf) + h[1][2];
            let (r0, r1, c0, c1) = (sy.floor(), sy.ceil(), sx.floor(), sx.ceil());
            let (dr, dc) = (sy - r0, sx - c0);
            let top = (1.0 - dc) * pixel(r0, c0) + dc * pixel(r0, c1);
            let bottom = (1.0 - dc) * pixel(r1, c0) + dc * pixel(r1, c1);
            out[r * cols + x] = (1.0 - dr) * top + dr * bottom;
        }
    }
    clip_warp_output(image, out);
}

/// skimage `_clip_warp_output` for `mode = 'constant'`, `cval = 0`.
fn clip_warp_output(input: &[f64], out: &mut [f64]) {
    let lo = input.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = input.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let out_lo = out.iter().copied().fold(f64::INFINITY, f64::min);
    let out_hi = out.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let preserve_cval = !(lo <= 0.0 && 0.0 <= hi) && out_lo <= 0.0 && 0.0 <= out_hi;
    for v in out.iter_mut() {
        if !(preserve_cval && *v == 0.0) {
            *v = v.clamp(lo, hi);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sha2::{Digest, Sha256};

    fn sha256_hex(images: &[[u8; PIXELS]]) -> String {
        let mut h = Sha256::new();
        for img in images {
            h.update(img);
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    #[test]
    fn seed1_dataset_matches_spec_table_digests() {
        let all = image_dataset(1, 66);
        assert_eq!(
            sha256_hex(&all),
            "f8906cc84663a5a459f5e0b88fc2a081ed35e07e7e6d1fbdff15571cbb5b0c94"
        );
        assert_eq!(
            sha256_hex(&all[..18]),
            "e57509e7aaf2f7b2bb86eb1dbb4f2b74adcd33c734fb14e7faf4a6f092ade32a"
        );
    }

    #[test]
    fn smaller_datasets_are_prefixes_of_the_same_stream() {
        let all = image_dataset(1, 34);
        for n in [10, 18] {
            assert_eq!(image_dataset(1, n)[..], all[..n]);
        }
    }

    #[test]
    fn spec_generation_parameters_of_first_images() {
        let (images, _) = generate_dataset(1, 3, 0);
        assert_eq!(images[0].angle_deg, 357);
        assert_eq!(images[0].pattern4x4, [1, 0, 0, 1, 1, 0, 0, 1, 0, 1, 0, 2, 1, 2, 0, 2]);
        assert_eq!(images[1].angle_deg, 7);
        assert_eq!(images[2].angle_deg, 49);
        assert_eq!(images[0].pre_rotation_values, [0.0, 127.0, 254.0]);
        // SPEC hex table, image 00, first row.
        assert_eq!(
            images[0].image_u8[..12],
            [0x5b, 0x7f, 0x7f, 0x24, 0, 0, 0, 0, 0, 0x4a, 0x62, 0x5b]
        );
    }

    #[test]
    fn rotation_by_zero_is_the_identity() {
        let mut rng = Mt19937::new(9);
        let img: Vec<f64> = (0..PIXELS).map(|_| rng.bounded(0, 254) as f64).collect();
        let mut out = vec![0.0; PIXELS];
        rotate(&img, SIDE, SIDE, 0.0, &mut out);
        assert_eq!(img, out);
    }

    #[test]
    fn rotation_keeps_values_in_input_range() {
        let mut rng = Mt19937::new(4);
        for angle in [1.0, 45.0, 90.0, 181.0, 358.0] {
            let img: Vec<f64> = (0..PIXELS).map(|_| 3.0 + rng.bounded(0, 200) as f64).collect();
            let mut out = vec![0.0; PIXELS];
            rotate(&img, SIDE, SIDE, angle, &mut out);
            // No zero in the input: corners that fall outside keep cval 0, the rest
            // are clipped into [3, 203].
            assert!(out.iter().all(|&v| v == 0.0 || (3.0..=203.0).contains(&v)));
        }
    }
}
