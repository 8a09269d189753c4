//! A conv whose kernel is a whole number of strides and which has no padding (ProcGen's first
//! layer: 8×8, stride 4) run as a q×q stride-1 conv over its input rearranged space-to-depth,
//! with no im2col matrix:
//!
//! ```text
//! S[b, I, J, (u, v, c)] = x[b, c, s·I + u, s·J + v]                  I < H/s, J < W/s, u, v < s
//! y[b, oh, ow, o]       = Σ_{di,dj<q} Σ_{u,v,c} S[b, oh+di, ow+dj, (u,v,c)] · W[o, c, s·di+u, s·dj+v]
//! ```
//! For one `di` the `q·s·s·C` values under `(dj, u, v, c)` are consecutive in `S`, and over
//! the whole `H/s × W/s` grid of positions (its last `q − 1` rows and columns are not outputs)
//! consecutive positions are `s·s·C` floats apart, across the whole batch. So each `di` is one
//! product `Y += A_di·W_di`, `A_di` a view of `S` whose rows overlap, and the positions that
//! are not outputs are dropped when a block of `Y` is copied out. On ProcGen's frames the
//! im2col matrix this avoids is 3.5× the input, and a train step would make it twice (forward,
//! and again for the weight gradient).
//!
//! The weight is kept as the `q` matrices `W_di` stacked, `[q·q·s·s·C, O]` = `[k·k·C, O]`
//! ([`SpaceToDepthConv::weight_to_blocks`]), the same size as [`Conv2d`]'s patch order.

use ndarray::{ArrayView1, ArrayView2, ArrayView4, ArrayViewMut2, Axis, ShapeBuilder, s};
use rayon::prelude::*;

use super::conv::{BlockScratch, Split, sum_parts};
use crate::error::{Error, Result, check_shape};
use crate::matmul::{Threads, gemm};

use super::Conv2d;

/// [`Conv2d`] through the space-to-depth form (see the module docs), for one input size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpaceToDepthConv {
    conv: Conv2d,
    /// Input height and width.
    h: usize,
    w: usize,
    /// Kernel side in strides.
    q: usize,
}

impl SpaceToDepthConv {
    /// The form of `conv` on `h × w` inputs, if it has one: no padding, the kernel a multiple
    /// of the stride, the input sides multiples of the stride and at least the kernel.
    pub fn new(conv: Conv2d, h: usize, w: usize) -> Option<Self> {
        let (k, s) = (conv.kernel, conv.stride);
        let fits = conv.padding == 0
            && s > 0
            && k > 0
            && k.is_multiple_of(s)
            && h.is_multiple_of(s)
            && w.is_multiple_of(s)
            && k <= h
            && k <= w;
        fits.then_some(Self {
            conv,
            h,
            w,
            q: k / s,
        })
    }

    /// `(H/s, W/s)`.
    fn grid(&self) -> (usize, usize) {
        (self.h / self.conv.stride, self.w / self.conv.stride)
    }

    /// Floats per position of `S`: `s·s·C`.
    fn depth(&self) -> usize {
        self.conv.stride * self.conv.stride * self.conv.in_channels
    }

    /// Columns of one `A_di`: `q·s·s·C`.
    fn block_len(&self) -> usize {
        self.q * self.depth()
    }

    /// Rows of `Y` per image: every position of the grid.
    fn rows_per_image(&self) -> usize {
        let (gh, gw) = self.grid();
        gh * gw
    }

    /// `(OH, OW)`.
    fn output_hw(&self) -> (usize, usize) {
        let (gh, gw) = self.grid();
        (gh - self.q + 1, gw - self.q + 1)
    }

    /// The length of `S` for `b` images: the rearranged input and the floats past it that
    /// the last rows of the `A_di` read (for positions that are not outputs).
    pub fn input_len(&self, b: usize) -> usize {
        let (_, gw) = self.grid();
        b * self.rows_per_image() * self.depth() + (self.q - 1) * (gw + 1) * self.depth()
    }

    /// `S` from `x` (logical `[B, C, H, W]`, any strides) into `dst` (`input_len(B)` floats;
    /// the tail is zeroed).
    pub fn rearrange(
        &self,
        x: ArrayView4<'_, f32>,
        dst: &mut [f32],
        threads: Threads,
    ) -> Result<()> {
        let b = x.shape()[0];
        check_shape(
            "conv input",
            x.shape(),
            &[b, self.conv.in_channels, self.h, self.w],
        )?;
        if dst.len() != self.input_len(b) {
            return Err(Error::count(
                "space-to-depth input",
                dst.len(),
                self.input_len(b),
            ));
        }
        let (image_len, s, c) = (
            self.rows_per_image() * self.depth(),
            self.conv.stride,
            self.conv.in_channels,
        );
        let (images, tail) = dst.split_at_mut(b * image_len);
        tail.fill(0.0);
        if image_len == 0 {
            return Ok(());
        }
        let x = x.permuted_axes([0, 2, 3, 1]);
        let (_, gw) = self.grid();
        let (run, row_len) = (s * c, self.w * c);
        let fill = |(bi, image): (usize, &mut [f32])| {
            let xi = x.index_axis(Axis(0), bi);
            // NHWC storage (the networks' frame buffers): s·C consecutive floats per (u, J).
            if let Some(xi) = xi.as_slice() {
                for (pos, cell) in image.chunks_exact_mut(self.depth()).enumerate() {
                    let (gi, gj) = (pos / gw, pos % gw);
                    for (u, dst) in cell.chunks_exact_mut(run).enumerate() {
                        let start = (gi * s + u) * row_len + gj * run;
                        copy_short(&xi[start..start + run], dst);
                    }
                }
                return;
            }
            for (pos, cell) in image.chunks_exact_mut(self.depth()).enumerate() {
                let (gi, gj) = (pos / gw, pos % gw);
                for u in 0..s {
                    for v in 0..s {
                        let dst = &mut cell[(u * s + v) * c..(u * s + v + 1) * c];
                        let src = xi.slice(s![gi * s + u, gj * s + v, ..]);
                        dst.iter_mut().zip(src).for_each(|(d, &v)| *d = v);
                    }
                }
            }
        };
        if threads.is_parallel() {
            images
                .par_chunks_exact_mut(image_len)
                .enumerate()
                .for_each(fill);
        } else {
            images
                .chunks_exact_mut(image_len)
                .enumerate()
                .for_each(fill);
        }
        Ok(())
    }

    /// `wb[di·q·s·s·C + (dj, u, v, c), o] ← w[o, (c, s·di + u, s·dj + v)]`: PyTorch's
    /// `[O, C·k·k]` weight as the stacked `W_di`.
    pub fn weight_to_blocks(
        &self,
        w: ArrayView2<'_, f32>,
        mut wb: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let (o, kk) = (self.conv.out_channels, self.conv.patch_len());
        check_shape("conv weight", w.shape(), &[o, kk])?;
        check_shape("space-to-depth weight", wb.shape(), &[kk, o])?;
        for (row, (c, i, j)) in self.block_order().enumerate() {
            let col = (c * self.conv.kernel + i) * self.conv.kernel + j;
            wb.row_mut(row).assign(&w.column(col));
        }
        Ok(())
    }

    /// The inverse of [`Self::weight_to_blocks`], for the weight gradient.
    pub fn grad_from_blocks(
        &self,
        dwb: ArrayView2<'_, f32>,
        mut dw: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let (o, kk) = (self.conv.out_channels, self.conv.patch_len());
        check_shape("space-to-depth gradient", dwb.shape(), &[kk, o])?;
        check_shape("conv gradient", dw.shape(), &[o, kk])?;
        for (row, (c, i, j)) in self.block_order().enumerate() {
            let col = (c * self.conv.kernel + i) * self.conv.kernel + j;
            dw.column_mut(col).assign(&dwb.row(row));
        }
        Ok(())
    }

    /// `(c, i, j)` of the kernel for each row of the stacked `W_di`, in row order.
    fn block_order(&self) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        let (q, s, c) = (self.q, self.conv.stride, self.conv.in_channels);
        (0..q).flat_map(move |di| {
            (0..q).flat_map(move |dj| {
                (0..s).flat_map(move |u| {
                    (0..s).flat_map(move |v| (0..c).map(move |ch| (ch, s * di + u, s * dj + v)))
                })
            })
        })
    }

    /// `A_di` for rows `first..first + rows` of the batch's grid positions.
    fn a_block<'s>(
        &self,
        input: &'s [f32],
        di: usize,
        first: usize,
        rows: usize,
    ) -> ArrayView2<'s, f32> {
        let (_, gw) = self.grid();
        let (e, len) = (self.depth(), self.block_len());
        let start = di * gw * e + first * e;
        debug_assert!(rows == 0 || start + (rows - 1) * e + len <= input.len());
        // SAFETY: `input` is `input_len(B)` long (checked by the callers), so for rows of the
        // batch's grid every element `start + r·e + k` (r < rows, k < q·e) lies inside it. The
        // rows overlap, which a read-only view allows.
        unsafe {
            ArrayView2::from_shape_ptr((rows, len).strides((e, 1)), input.as_ptr().add(start))
        }
    }

    fn check_input(&self, input: &[f32], b: usize) -> Result<()> {
        if input.len() != self.input_len(b) {
            return Err(Error::count(
                "space-to-depth input",
                input.len(),
                self.input_len(b),
            ));
        }
        Ok(())
    }

    /// Images per block so that a block's grid rows of `Y` take about `bytes` (at least one).
    fn images_per_block(&self, bytes: usize) -> usize {
        let image = self.rows_per_image() * self.conv.out_channels * std::mem::size_of::<f32>();
        (bytes / image.max(1)).max(1)
    }

    /// `y ← conv(x) + b` from `S` ([`Self::rearrange`]) for `b` images; `wb` from
    /// [`Self::weight_to_blocks`]; `y`: `[B·OH·OW, O]` (NHWC storage). Blocks of images
    /// (`Y` about `block_bytes` each) shared out to `threads` in contiguous parts.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        input: &[f32],
        b: usize,
        wb: ArrayView2<'_, f32>,
        bias: Option<ArrayView1<'_, f32>>,
        mut y: ArrayViewMut2<'_, f32>,
        block_bytes: usize,
        scratch: &mut Vec<BlockScratch>,
        threads: Threads,
    ) -> Result<()> {
        self.check_input(input, b)?;
        let (o, (oh, ow), (_, gw)) = (self.conv.out_channels, self.output_hw(), self.grid());
        check_shape(
            "space-to-depth weight",
            wb.shape(),
            &[self.conv.patch_len(), o],
        )?;
        check_shape("conv output", y.shape(), &[b * oh * ow, o])?;
        if let Some(bias) = bias {
            check_shape("conv bias", bias.shape(), &[o])?;
        }
        if b == 0 {
            return Ok(());
        }
        let bias = bias.map(|b| b.to_vec());
        let (grid_rows, len) = (self.rows_per_image(), self.block_len());
        let block = self.images_per_block(block_bytes);
        let split = Split::new(b, threads, scratch);
        let parts: Vec<_> = y
            .axis_chunks_iter_mut(Axis(0), split.images * oh * ow)
            .zip(scratch.iter_mut())
            .enumerate()
            .collect();
        split.run(parts, |(p, (mut y, s))| {
            let first = p * split.images;
            let images = y.nrows() / (oh * ow);
            for start in (0..images).step_by(block) {
                let end = (start + block).min(images);
                s.cols.reshape(&[(end - start) * grid_rows, o]);
                let mut full = s.cols.view2_mut();
                for di in 0..self.q {
                    let alpha = if di == 0 { 0.0 } else { 1.0 };
                    let a = self.a_block(input, di, (first + start) * grid_rows, full.nrows());
                    let w = wb.slice(s![di * len..(di + 1) * len, ..]);
                    gemm(alpha, &mut full, 1.0, a, w, Threads::single())?;
                }
                // Each grid row's first OW positions are a run of output rows.
                let full = s.cols.as_slice();
                let out = y
                    .slice_mut(s![start * oh * ow..end * oh * ow, ..])
                    .into_slice()
                    .ok_or_else(|| layout_error("conv output"))?;
                let runs = out.chunks_exact_mut(ow * o).enumerate();
                for (i_r, dst) in runs {
                    let (i, r) = (i_r / oh, i_r % oh);
                    let from = (i * grid_rows + r * gw) * o;
                    let src = &full[from..from + ow * o];
                    match bias.as_deref() {
                        Some(bias) => {
                            for (d, v) in dst.chunks_exact_mut(o).zip(src.chunks_exact(o)) {
                                for ((d, &v), &b) in d.iter_mut().zip(v).zip(bias) {
                                    *d = v + b;
                                }
                            }
                        }
                        None => dst.copy_from_slice(src),
                    }
                }
            }
            Ok(())
        })
    }

    /// The weight gradient of [`Self::forward`] (stacked like `wb`) and, when asked for, the
    /// bias gradient, from `S` and `dy` (`[B·OH·OW, O]`). Each part sums its own gradient,
    /// the parts are added at the end: the summation order depends on the thread count, not
    /// on timing.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        input: &[f32],
        b: usize,
        dy: ArrayView2<'_, f32>,
        mut d_wb: ArrayViewMut2<'_, f32>,
        d_bias: Option<ndarray::ArrayViewMut1<'_, f32>>,
        block_bytes: usize,
        scratch: &mut Vec<BlockScratch>,
        threads: Threads,
    ) -> Result<()> {
        self.check_input(input, b)?;
        let (o, kk, (oh, ow), (_, gw)) = (
            self.conv.out_channels,
            self.conv.patch_len(),
            self.output_hw(),
            self.grid(),
        );
        check_shape("conv d_output", dy.shape(), &[b * oh * ow, o])?;
        check_shape("space-to-depth d_weight", d_wb.shape(), &[kk, o])?;
        if let Some(mut db) = d_bias {
            check_shape("conv d_bias", db.shape(), &[o])?;
            db.assign(&dy.sum_axis(Axis(0)));
        }
        if b == 0 {
            d_wb.fill(0.0);
            return Ok(());
        }
        let (grid_rows, len) = (self.rows_per_image(), self.block_len());
        let block = self.images_per_block(block_bytes);
        let split = Split::new(b, threads, scratch);
        let parts: Vec<_> = scratch.iter_mut().take(split.parts).enumerate().collect();
        split.run(parts, |(p, s)| {
            let first = p * split.images;
            let images = split.images.min(b - first);
            // `[O, k·k·C]` column-major is the stacked `[k·k·C, O]` row-major.
            s.weight_grad_part(o, kk);
            for start in (0..images).step_by(block) {
                let end = (start + block).min(images);
                s.d_cols.reshape(&[(end - start) * grid_rows, o]);
                let full = s.d_cols.as_mut_slice();
                full.fill(0.0);
                let rows = (first + start) * oh * ow..(first + end) * oh * ow;
                let dy = dy.slice(s![rows, ..]);
                let dy = dy.as_slice().ok_or_else(|| layout_error("conv d_output"))?;
                for (i_r, src) in dy.chunks_exact(ow * o).enumerate() {
                    let (i, r) = (i_r / oh, i_r % oh);
                    let from = (i * grid_rows + r * gw) * o;
                    full[from..from + ow * o].copy_from_slice(src);
                }
                let full = s.d_cols.view2();
                let alpha = if start == 0 { 0.0 } else { 1.0 };
                for di in 0..self.q {
                    let a = self.a_block(input, di, (first + start) * grid_rows, full.nrows());
                    let mut acc = s.d_wp.slice_mut(s![.., di * len..(di + 1) * len]);
                    gemm(alpha, &mut acc, 1.0, full.t(), a, Threads::single())?;
                }
            }
            Ok(())
        })?;
        sum_parts(
            d_wb.reversed_axes(),
            scratch[..split.parts].iter().map(|p| p.d_wp.view()),
        );
        Ok(())
    }
}

/// Copies a short run inline (conv1's runs are 12 floats; a `memcpy` call each cost more
/// than the copy).
#[inline]
fn copy_short(src: &[f32], dst: &mut [f32]) {
    for (d, &v) in dst.iter_mut().zip(src) {
        *d = v;
    }
}

fn layout_error(what: &'static str) -> Error {
    Error::value(what, "a non-contiguous view", "must be in standard layout")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{assert_close, random_array};
    use ndarray::{Array2, Array4};

    /// Against the im2col conv: output, bias, weight and bias gradients, on one thread and
    /// two, for ProcGen's conv1 and a small odd case, with blocks smaller than the batch.
    #[test]
    fn matches_the_im2col_conv() {
        for (conv, h, w, b) in [
            (Conv2d::new(3, 32, 8, 4, 0), 64, 64, 5),
            (Conv2d::new(2, 3, 6, 2, 0), 8, 10, 3),
            (Conv2d::new(1, 2, 2, 2, 0), 4, 4, 2),
        ] {
            let s2d = SpaceToDepthConv::new(conv, h, w).expect("applies");
            let (oh, ow) = conv.output_hw(h, w).unwrap();
            assert_eq!(s2d.output_hw(), (oh, ow));
            let x: Array4<f32> = random_array(&[b, conv.in_channels, h, w], 3)
                .mapv(|v| v as f32)
                .into_dimensionality()
                .unwrap();
            let wt: Array2<f32> = random_array(&[conv.out_channels, conv.patch_len()], 4)
                .mapv(|v| v as f32)
                .into_dimensionality()
                .unwrap();
            let bias = ndarray::Array1::from_shape_fn(conv.out_channels, |i| i as f32 * 0.1 - 0.2);
            let n = b * oh * ow;
            let dy: Array2<f32> = random_array(&[n, conv.out_channels], 5)
                .mapv(|v| v as f32)
                .into_dimensionality()
                .unwrap();

            let mut wp = Array2::zeros((conv.out_channels, conv.patch_len()));
            conv.weight_to_patch_order(wt.view(), wp.view_mut())
                .unwrap();
            let mut cols = Array2::zeros((n, conv.patch_len()));
            let mut y_ref = Array2::zeros((n, conv.out_channels));
            let t1 = Threads::single();
            conv.forward(
                x.view(),
                wp.view(),
                Some(bias.view()),
                cols.view_mut(),
                y_ref.view_mut(),
                t1,
            )
            .unwrap();
            let mut dwp = Array2::zeros(wp.dim());
            let mut db_ref = ndarray::Array1::zeros(conv.out_channels);
            let x_shape = [b, conv.in_channels, h, w];
            conv.backward(
                x_shape,
                cols.view(),
                wp.view(),
                dy.view(),
                None,
                dwp.view_mut(),
                Some(db_ref.view_mut()),
                t1,
            )
            .unwrap();
            let mut dw_ref = Array2::zeros(wt.dim());
            conv.grad_from_patch_order(dwp.view(), dw_ref.view_mut())
                .unwrap();

            let mut wb = Array2::zeros((conv.patch_len(), conv.out_channels));
            s2d.weight_to_blocks(wt.view(), wb.view_mut()).unwrap();
            let mut back = Array2::zeros(wt.dim());
            s2d.grad_from_blocks(wb.view(), back.view_mut()).unwrap();
            assert_eq!(back, wt, "the block order inverts");
            for threads in [Threads::single(), Threads::new(2)] {
                let mut input = vec![f32::NAN; s2d.input_len(b)];
                s2d.rearrange(x.view(), &mut input, threads).unwrap();
                let mut scratch = Vec::new();
                // One image's Y per block.
                let block = s2d.rows_per_image() * conv.out_channels * 4;
                let mut y = Array2::from_elem((n, conv.out_channels), f32::NAN);
                s2d.forward(
                    &input,
                    b,
                    wb.view(),
                    Some(bias.view()),
                    y.view_mut(),
                    block,
                    &mut scratch,
                    threads,
                )
                .unwrap();
                assert_close(
                    "s2d y",
                    &y.mapv(f64::from).into_dyn(),
                    &y_ref.mapv(f64::from).into_dyn(),
                    1e-5,
                );
                let mut dwb = Array2::from_elem(wb.dim(), f32::NAN);
                let mut db = ndarray::Array1::from_elem(conv.out_channels, f32::NAN);
                s2d.backward(
                    &input,
                    b,
                    dy.view(),
                    dwb.view_mut(),
                    Some(db.view_mut()),
                    block,
                    &mut scratch,
                    threads,
                )
                .unwrap();
                let mut dw = Array2::zeros(wt.dim());
                s2d.grad_from_blocks(dwb.view(), dw.view_mut()).unwrap();
                // Sums over every output position in f32 (1,125 terms for conv1), ordered
                // differently.
                assert_close(
                    "s2d dW",
                    &dw.mapv(f64::from).into_dyn(),
                    &dw_ref.mapv(f64::from).into_dyn(),
                    1e-4,
                );
                assert_close(
                    "s2d db",
                    &db.mapv(f64::from).into_dyn(),
                    &db_ref.mapv(f64::from).into_dyn(),
                    1e-5,
                );
            }
        }
    }

    #[test]
    fn only_whole_strides_without_padding() {
        assert!(SpaceToDepthConv::new(Conv2d::new(3, 32, 8, 4, 0), 64, 64).is_some());
        assert!(SpaceToDepthConv::new(Conv2d::new(32, 64, 4, 2, 0), 15, 15).is_none());
        assert!(SpaceToDepthConv::new(Conv2d::new(64, 64, 3, 1, 1), 6, 6).is_none());
        assert!(SpaceToDepthConv::new(Conv2d::new(3, 8, 6, 4, 0), 64, 64).is_none());
    }

    #[test]
    fn wrong_sizes_are_errors() {
        let s2d = SpaceToDepthConv::new(Conv2d::new(1, 2, 2, 2, 0), 4, 4).unwrap();
        let x = Array4::<f32>::zeros((2, 1, 4, 4));
        let mut short = vec![0.0; s2d.input_len(2) - 1];
        let err = s2d
            .rearrange(x.view(), &mut short, Threads::single())
            .unwrap_err();
        assert!(err.to_string().contains("space-to-depth input"), "{err}");
        let wb = Array2::<f32>::zeros((4, 2));
        let mut y = Array2::<f32>::zeros((3, 2));
        let input = vec![0.0; s2d.input_len(2)];
        let err = s2d
            .forward(
                &input,
                2,
                wb.view(),
                None,
                y.view_mut(),
                1 << 20,
                &mut Vec::new(),
                Threads::single(),
            )
            .unwrap_err();
        assert!(err.to_string().contains("conv output"), "{err}");
    }
}
