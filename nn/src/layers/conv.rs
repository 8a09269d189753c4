//! 2-D convolution (square kernel, stride, zero padding, no dilation, one group) as im2col
//! followed by a GEMM, with activations stored channels-last (NHWC): over the whole batch
//! ([`Conv2d::forward`], [`Conv2d::backward`], keeping `cols`), or a cache-sized block of
//! images at a time on each thread ([`Conv2d::forward_in_blocks`],
//! [`Conv2d::backward_in_blocks`], making `cols` again for the backward pass).
//!
//! ```text
//! cols[(b,oh,ow), (i,j,c)] = x[b, c, oh·s + i − p, ow·s + j − p]   (0 outside the image)
//! y[(b,oh,ow), o]          = Σ_K cols[(b,oh,ow), K] · Wp[o, K] + bias[o]
//! backward: dWp = dyᵀ·cols,  db = Σ dy,  dcols = dy·Wp,  dx = col2im(dcols)  (scatter-add)
//! ```
//! Why channels-last: a patch row `(j, c)` of an NHWC image is `k·C` contiguous floats, so
//! im2col and col2im are block copies and adds instead of strided gathers, and the products
//! come out in the shapes `gemm` runs fastest (on the ProcGen batch of 640 frames the weight
//! gradient `dyᵀ·cols` ran 2–3× faster than `dy·colsᵀ` in the channel-major layout).
//!
//! The output `[B·OH·OW, O]` is NHWC storage; [`nhwc_view`] gives it back as the logical NCHW
//! view that the next conv layer and [`crate::layers::flatten_nchw`] read. The input may be any
//! logical NCHW view; NHWC storage takes the fast path.
//!
//! Weights stay PyTorch's `[O, C, kh, kw]` everywhere outside this module (masks, scores,
//! snapshots); [`Conv2d::weight_to_patch_order`] makes the `[O, (i,j,c)]` matrix `Wp` the
//! products use, and [`Conv2d::grad_from_patch_order`] turns `dWp` back.

use ndarray::{
    Array2, ArrayView1, ArrayView2, ArrayView3, ArrayView4, ArrayViewMut2, ArrayViewMut3,
    ArrayViewMut4, Axis, ShapeBuilder, s,
};
use rayon::prelude::*;

use crate::buffer::Buffer;
use crate::error::{Error, Result, check_shape};
use crate::matmul::{Threads, gemm};

/// A conv layer's geometry (PyTorch `nn.Conv2d` with a square kernel, dilation 1, groups 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2d {
    /// Input channels C.
    pub in_channels: usize,
    /// Output channels O.
    pub out_channels: usize,
    /// Kernel side k (kh = kw = k).
    pub kernel: usize,
    /// Stride s (both axes).
    pub stride: usize,
    /// Zero padding p (both axes, both sides).
    pub padding: usize,
}

/// The input-gradient outputs of [`Conv2d::backward`]: a `[B·OH·OW, k·k·C]` scratch matrix
/// (standard layout) and the logical NCHW `dx` it is scattered into (overwritten).
pub struct ConvInputGrad<'a> {
    /// Scratch for `dy·Wp`.
    pub d_cols: ArrayViewMut2<'a, f32>,
    /// The input gradient, logical `[B, C, H, W]`.
    pub dx: ArrayViewMut4<'a, f32>,
}

#[derive(Debug, Clone, Copy)]
struct Geom {
    h: usize,
    w: usize,
    c: usize,
    oh: usize,
    ow: usize,
    k: usize,
    s: usize,
    p: usize,
}

impl Conv2d {
    /// A conv layer; `stride` must be ≥ 1 (checked when it runs).
    pub const fn new(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> Self {
        Self {
            in_channels,
            out_channels,
            kernel,
            stride,
            padding,
        }
    }

    /// PyTorch's weight shape `[O, C, k, k]`.
    pub fn weight_shape(&self) -> [usize; 4] {
        [
            self.out_channels,
            self.in_channels,
            self.kernel,
            self.kernel,
        ]
    }

    /// The fan-in `C·k·k`, also the width of a flattened weight row and of a `cols` row.
    pub fn patch_len(&self) -> usize {
        self.in_channels * self.kernel * self.kernel
    }

    /// `(OH, OW)` for an `H × W` input: `(H + 2p − k)/s + 1`.
    pub fn output_hw(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        if self.stride == 0 {
            return Err(Error::value("conv stride", 0, "must be at least 1"));
        }
        if self.kernel == 0 {
            return Err(Error::value("conv kernel", 0, "must be at least 1"));
        }
        let (hp, wp) = (h + 2 * self.padding, w + 2 * self.padding);
        if hp < self.kernel || wp < self.kernel {
            return Err(Error::value(
                "conv input size",
                format!("{h}x{w}"),
                format!(
                    "padded input must be at least the {0}x{0} kernel",
                    self.kernel
                ),
            ));
        }
        Ok((
            (hp - self.kernel) / self.stride + 1,
            (wp - self.kernel) / self.stride + 1,
        ))
    }

    /// `wp[o, (i·k + j)·C + c] ← w[o, (c·k + i)·k + j]`: PyTorch's `[O, C·k·k]` weight in the
    /// patch order of `cols`. Both in standard layout.
    pub fn weight_to_patch_order(
        &self,
        w: ArrayView2<'_, f32>,
        wp: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let (o, c, k) = (self.out_channels, self.in_channels, self.kernel);
        let w4 = w
            .into_shape_with_order((o, c, k, k))
            .map_err(|_| layout_error("conv weight", &[o, c * k * k]))?;
        let mut wp4 = wp
            .into_shape_with_order((o, k, k, c))
            .map_err(|_| layout_error("conv patch-order weight", &[o, k * k * c]))?;
        // Per output channel a [C, k·k] → [k·k, C] transpose. ndarray's `assign` over the
        // permuted view walked lanes of k (3 to 8) elements: 45% of a batch-1 forward (what
        // the evaluator runs per step), and this loop still ~30%, which is why snapshots keep
        // the result (`NatureCnn::set_pinned_weights`).
        let (Some(src), Some(dst)) = (w4.as_slice(), wp4.as_slice_mut()) else {
            return Err(layout_error("conv weight", &[o, c * k * k]));
        };
        transpose_rows(src, dst, c, k * k);
        Ok(())
    }

    /// The inverse of [`Self::weight_to_patch_order`], for the weight gradient.
    pub fn grad_from_patch_order(
        &self,
        dwp: ArrayView2<'_, f32>,
        dw: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let (o, c, k) = (self.out_channels, self.in_channels, self.kernel);
        let dwp4 = dwp
            .into_shape_with_order((o, k, k, c))
            .map_err(|_| layout_error("conv patch-order gradient", &[o, k * k * c]))?;
        let mut dw4 = dw
            .into_shape_with_order((o, c, k, k))
            .map_err(|_| layout_error("conv gradient", &[o, c * k * k]))?;
        let (Some(src), Some(dst)) = (dwp4.as_slice(), dw4.as_slice_mut()) else {
            return Err(layout_error("conv gradient", &[o, c * k * k]));
        };
        transpose_rows(src, dst, k * k, c);
        Ok(())
    }

    /// `y ← im2col(x)·Wpᵀ + b`, keeping `cols` for the backward pass.
    ///
    /// `x`: logical `[B, C, H, W]`; `wp`: `[O, k·k·C]` ([`Self::weight_to_patch_order`]);
    /// `cols`: `[B·OH·OW, k·k·C]` in standard layout; `y`: `[B·OH·OW, O]` (NHWC storage).
    pub fn forward(
        &self,
        x: ArrayView4<'_, f32>,
        wp: ArrayView2<'_, f32>,
        bias: Option<ArrayView1<'_, f32>>,
        mut cols: ArrayViewMut2<'_, f32>,
        mut y: ArrayViewMut2<'_, f32>,
        threads: Threads,
    ) -> Result<()> {
        let g = self.geometry(x.shape())?;
        let n = x.shape()[0] * g.oh * g.ow;
        check_shape(
            "conv weight",
            wp.shape(),
            &[self.out_channels, self.patch_len()],
        )?;
        check_shape("conv output", y.shape(), &[n, self.out_channels])?;
        self.im2col(x, cols.view_mut(), threads)?;
        let alpha = match bias {
            Some(b) => {
                check_shape("conv bias", b.shape(), &[self.out_channels])?;
                for mut row in y.axis_iter_mut(Axis(0)) {
                    row.assign(&b);
                }
                1.0
            }
            None => 0.0,
        };
        gemm(alpha, &mut y, 1.0, cols.view(), wp.t(), threads)
    }

    /// [`Self::forward`] a block of images at a time, each block's im2col rows (about
    /// `block_bytes`) made in a scratch block that stays in cache and dropped after its product.
    /// The images are shared out to `threads` in contiguous parts, one scratch each, every
    /// product on one thread: the batch-640 matrices went through DRAM and split over threads
    /// along their short side. `y`: `[B·OH·OW, O]`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_in_blocks(
        &self,
        x: ArrayView4<'_, f32>,
        wp: ArrayView2<'_, f32>,
        bias: Option<ArrayView1<'_, f32>>,
        mut y: ArrayViewMut2<'_, f32>,
        block_bytes: usize,
        scratch: &mut Vec<BlockScratch>,
        threads: Threads,
    ) -> Result<()> {
        let g = self.geometry(x.shape())?;
        let (b, per_image) = (x.shape()[0], g.oh * g.ow);
        check_shape(
            "conv output",
            y.shape(),
            &[b * per_image, self.out_channels],
        )?;
        if b == 0 || per_image == 0 {
            return Ok(());
        }
        let block = self.images_per_block(&g, block_bytes);
        let split = Split::new(b, threads, scratch);
        let kk = self.patch_len();
        let parts: Vec<_> = y
            .axis_chunks_iter_mut(Axis(0), split.images * per_image)
            .zip(scratch.iter_mut())
            .enumerate()
            .collect();
        split.run(parts, |(p, (mut y, s))| {
            let first = p * split.images;
            let images = y.nrows() / per_image;
            for start in (0..images).step_by(block) {
                let end = (start + block).min(images);
                s.cols.reshape(&[(end - start) * per_image, kk]);
                self.forward(
                    x.slice(s![first + start..first + end, .., .., ..]),
                    wp,
                    bias,
                    s.cols.view2_mut(),
                    y.slice_mut(s![start * per_image..end * per_image, ..]),
                    Threads::single(),
                )?;
            }
            Ok(())
        })
    }

    /// The gradients of [`Self::forward_in_blocks`] from its input `x` (logical `[B, C, H, W]`):
    /// `dWp ← dyᵀ·cols`, `db ← Σ dy` (when asked for) and, when `dx` is given,
    /// `dx ← col2im(dy·Wp)`, with each block's im2col rows made again from `x` in cache instead
    /// of kept from the forward pass. Each part sums its own weight gradient, the parts are
    /// added at the end: the summation order depends on the thread count, not on timing.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_in_blocks(
        &self,
        x: ArrayView4<'_, f32>,
        wp: ArrayView2<'_, f32>,
        dy: ArrayView2<'_, f32>,
        dx: Option<ArrayViewMut4<'_, f32>>,
        mut d_wp: ArrayViewMut2<'_, f32>,
        d_bias: Option<ndarray::ArrayViewMut1<'_, f32>>,
        block_bytes: usize,
        scratch: &mut Vec<BlockScratch>,
        threads: Threads,
    ) -> Result<()> {
        let g = self.geometry(x.shape())?;
        let (b, per_image) = (x.shape()[0], g.oh * g.ow);
        let (o, kk) = (self.out_channels, self.patch_len());
        check_shape("conv weight", wp.shape(), &[o, kk])?;
        check_shape("conv d_output", dy.shape(), &[b * per_image, o])?;
        check_shape("conv d_weight", d_wp.shape(), &[o, kk])?;
        if let Some(dx) = &dx {
            check_shape("conv d_input", dx.shape(), x.shape())?;
        }
        if let Some(mut db) = d_bias {
            check_shape("conv d_bias", db.shape(), &[o])?;
            db.assign(&dy.sum_axis(Axis(0)));
        }
        if b == 0 || per_image == 0 {
            d_wp.fill(0.0);
            if let Some(mut dx) = dx {
                dx.fill(0.0);
            }
            return Ok(());
        }
        // A block's im2col rows and their gradient share the cache.
        let bytes = if dx.is_some() {
            block_bytes / 2
        } else {
            block_bytes
        };
        let block = self.images_per_block(&g, bytes);
        let split = Split::new(b, threads, scratch);
        let mut dx = dx;
        let dx_parts: Vec<Option<ArrayViewMut4<'_, f32>>> = match dx.as_mut() {
            Some(dx) => dx
                .axis_chunks_iter_mut(Axis(0), split.images)
                .map(Some)
                .collect(),
            None => (0..split.parts).map(|_| None).collect(),
        };
        let parts: Vec<_> = dx_parts
            .into_iter()
            .zip(scratch.iter_mut())
            .enumerate()
            .collect();
        split.run(parts, |(p, (mut dx, s))| {
            let first = p * split.images;
            let images = split.images.min(b - first);
            s.weight_grad_part(o, kk);
            for start in (0..images).step_by(block) {
                let end = (start + block).min(images);
                let rows = first * per_image + start * per_image..(first + end) * per_image;
                let dy = dy.slice(s![rows, ..]);
                s.cols.reshape(&[(end - start) * per_image, kk]);
                self.im2col(
                    x.slice(s![first + start..first + end, .., .., ..]),
                    s.cols.view2_mut(),
                    Threads::single(),
                )?;
                // Column-major: `gemm` ran these long, thin sums 1.3–1.6× faster into it.
                let alpha = if start == 0 { 0.0 } else { 1.0 };
                gemm(
                    alpha,
                    &mut s.d_wp.view_mut(),
                    1.0,
                    dy.t(),
                    s.cols.view2(),
                    Threads::single(),
                )?;
                if let Some(dx) = &mut dx {
                    s.d_cols.reshape(&[(end - start) * per_image, kk]);
                    gemm(
                        0.0,
                        &mut s.d_cols.view2_mut(),
                        1.0,
                        dy,
                        wp,
                        Threads::single(),
                    )?;
                    self.col2im(
                        s.d_cols.view2(),
                        dx.slice_mut(s![start..end, .., .., ..]),
                        Threads::single(),
                    )?;
                }
            }
            Ok(())
        })?;
        sum_parts(d_wp, scratch[..split.parts].iter().map(|p| p.d_wp.view()));
        Ok(())
    }

    /// Images per block so that a block's im2col rows take about `bytes` (at least one).
    fn images_per_block(&self, g: &Geom, bytes: usize) -> usize {
        let image = g.oh * g.ow * self.patch_len() * std::mem::size_of::<f32>();
        (bytes / image.max(1)).max(1)
    }

    /// `dWp ← dyᵀ·cols`, `db ← Σ dy` (when asked for) and, when `input_grad` is given,
    /// `dx ← col2im(dy·Wp)`. `x_shape` is the forward input's `[B, C, H, W]`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        x_shape: [usize; 4],
        cols: ArrayView2<'_, f32>,
        wp: ArrayView2<'_, f32>,
        dy: ArrayView2<'_, f32>,
        input_grad: Option<ConvInputGrad<'_>>,
        mut d_wp: ArrayViewMut2<'_, f32>,
        d_bias: Option<ndarray::ArrayViewMut1<'_, f32>>,
        threads: Threads,
    ) -> Result<()> {
        let g = self.geometry(&x_shape)?;
        let n = x_shape[0] * g.oh * g.ow;
        let kk = self.patch_len();
        check_shape("conv cols", cols.shape(), &[n, kk])?;
        check_shape("conv weight", wp.shape(), &[self.out_channels, kk])?;
        check_shape("conv d_output", dy.shape(), &[n, self.out_channels])?;
        check_shape("conv d_weight", d_wp.shape(), &[self.out_channels, kk])?;
        weight_grad(dy, cols, d_wp.view_mut(), threads)?;
        if let Some(mut db) = d_bias {
            check_shape("conv d_bias", db.shape(), &[self.out_channels])?;
            db.assign(&dy.sum_axis(Axis(0)));
        }
        if let Some(ConvInputGrad { mut d_cols, dx }) = input_grad {
            check_shape("conv d_cols", d_cols.shape(), &[n, kk])?;
            check_shape("conv d_input", dx.shape(), &x_shape)?;
            gemm(0.0, &mut d_cols, 1.0, dy, wp, threads)?;
            self.col2im(d_cols.view(), dx, threads)?;
        }
        Ok(())
    }

    /// `cols ← im2col(x)`; `x` logical `[B, C, H, W]`, `cols` `[B·OH·OW, k·k·C]` standard
    /// layout.
    pub fn im2col(
        &self,
        x: ArrayView4<'_, f32>,
        mut cols: ArrayViewMut2<'_, f32>,
        threads: Threads,
    ) -> Result<()> {
        let g = self.geometry(x.shape())?;
        let b = x.shape()[0];
        check_shape(
            "conv cols",
            cols.shape(),
            &[b * g.oh * g.ow, self.patch_len()],
        )?;
        let cols = cols
            .as_slice_mut()
            .ok_or_else(|| layout_error("conv cols", &[b * g.oh * g.ow, self.patch_len()]))?;
        let x = x.permuted_axes([0, 2, 3, 1]);
        let image_len = g.oh * g.ow * self.patch_len();
        let fill = |(bi, image): (usize, &mut [f32])| {
            im2col_image(&g, x.index_axis(Axis(0), bi), image);
        };
        if image_len == 0 {
            return Ok(());
        }
        // Images own disjoint blocks of rows, so they can be filled in parallel.
        if threads.is_parallel() {
            cols.par_chunks_exact_mut(image_len)
                .enumerate()
                .for_each(fill);
        } else {
            cols.chunks_exact_mut(image_len).enumerate().for_each(fill);
        }
        Ok(())
    }

    /// `dx ← col2im(d_cols)`: each entry of `d_cols` is added back to the input pixel it was
    /// read from (overwrites `dx`).
    pub fn col2im(
        &self,
        d_cols: ArrayView2<'_, f32>,
        dx: ArrayViewMut4<'_, f32>,
        threads: Threads,
    ) -> Result<()> {
        let g = self.geometry(dx.shape())?;
        let b = dx.shape()[0];
        let rows = b * g.oh * g.ow;
        check_shape("conv d_cols", d_cols.shape(), &[rows, self.patch_len()])?;
        let d_cols = d_cols
            .to_slice()
            .ok_or_else(|| layout_error("conv d_cols", &[rows, self.patch_len()]))?;
        let mut dx = dx.permuted_axes([0, 2, 3, 1]);
        let image_len = g.oh * g.ow * self.patch_len();
        if image_len == 0 {
            dx.fill(0.0);
            return Ok(());
        }
        // Images own disjoint parts of dx, so they can be scattered in parallel.
        let images = d_cols.chunks_exact(image_len);
        if threads.is_parallel() {
            dx.axis_iter_mut(Axis(0))
                .into_par_iter()
                .zip(images.collect::<Vec<_>>())
                .for_each(|(dxi, src)| col2im_image(&g, src, dxi));
        } else {
            for (dxi, src) in dx.axis_iter_mut(Axis(0)).zip(images) {
                col2im_image(&g, src, dxi);
            }
        }
        Ok(())
    }

    fn geometry(&self, x_shape: &[usize]) -> Result<Geom> {
        let &[b, c, h, w] = x_shape else {
            return Err(Error::shape(
                "conv input",
                x_shape,
                &[0, self.in_channels, 0, 0],
            ));
        };
        if c != self.in_channels {
            return Err(Error::shape(
                "conv input",
                x_shape,
                &[b, self.in_channels, h, w],
            ));
        }
        let (oh, ow) = self.output_hw(h, w)?;
        Ok(Geom {
            h,
            w,
            c,
            oh,
            ow,
            k: self.kernel,
            s: self.stride,
            p: self.padding,
        })
    }
}

/// One thread's scratch for [`Conv2d::forward_in_blocks`] and [`Conv2d::backward_in_blocks`]:
/// an im2col block, its gradient and the thread's share of the weight gradient. A network
/// keeps one per thread and reuses them from layer to layer and call to call.
#[derive(Debug, Clone, Default)]
pub struct BlockScratch {
    pub(crate) cols: Buffer,
    pub(crate) d_cols: Buffer,
    /// `[O, k·k·C]`, column-major.
    pub(crate) d_wp: Array2<f32>,
}

impl BlockScratch {
    /// Makes this part's weight gradient `[O, k·k·C]`, column-major, if it is not already.
    pub(crate) fn weight_grad_part(&mut self, o: usize, kk: usize) {
        if self.d_wp.dim() != (o, kk) || !self.d_wp.t().is_standard_layout() {
            self.d_wp = Array2::zeros((o, kk).f());
        }
    }
}

/// `dst ← Σ parts`, in order (the threads' partial weight gradients).
pub(crate) fn sum_parts<'a>(
    mut dst: ArrayViewMut2<'_, f32>,
    mut parts: impl Iterator<Item = ArrayView2<'a, f32>>,
) {
    match parts.next() {
        Some(first) => dst.assign(&first),
        None => dst.fill(0.0),
    }
    for part in parts {
        dst += &part;
    }
}

/// A batch of images shared out in contiguous parts of `images` each, one per thread.
pub(crate) struct Split {
    pub(crate) parts: usize,
    pub(crate) images: usize,
}

impl Split {
    /// Also gives `scratch` at least one entry per part.
    pub(crate) fn new(batch: usize, threads: Threads, scratch: &mut Vec<BlockScratch>) -> Self {
        let parts = threads.count().min(batch).max(1);
        let images = batch.div_ceil(parts);
        let parts = batch.div_ceil(images);
        if scratch.len() < parts {
            scratch.resize_with(parts, BlockScratch::default);
        }
        Self { parts, images }
    }

    /// `f` on every part, in parallel when there is more than one (there is only one on one
    /// thread, so rayon is not entered then).
    pub(crate) fn run<T: Send>(
        &self,
        parts: Vec<T>,
        f: impl Fn(T) -> Result<()> + Send + Sync,
    ) -> Result<()> {
        if self.parts > 1 {
            parts.into_par_iter().try_for_each(f)
        } else {
            parts.into_iter().try_for_each(f)
        }
    }
}

/// Fewest `cols` rows per thread for [`weight_grad`] to split the sum over threads.
const MIN_ROWS_PER_THREAD: usize = 256;

/// `d_wp ← dyᵀ·cols`, a long sum over the `B·OH·OW` rows into a small `[O, k·k·C]` result.
///
/// `gemm` splits a product over threads along its output, which is too small here: on two
/// threads it ran conv1's weight gradient at batch 640 slower than on one. Instead each
/// thread sums its own slice of rows on one thread and the partial results are added. Each
/// partial is summed into column-major storage: `gemm` ran these long, thin products 1.3–1.6×
/// faster into `[O, k·k·C]` stored column-major than row-major.
/// The summation order depends on the thread count, not on timing.
fn weight_grad(
    dy: ArrayView2<'_, f32>,
    cols: ArrayView2<'_, f32>,
    d_wp: ArrayViewMut2<'_, f32>,
    threads: Threads,
) -> Result<()> {
    let rows = dy.nrows();
    let parts = threads.count().min(rows / MIN_ROWS_PER_THREAD).max(1);
    let chunk = rows.div_ceil(parts);
    let mut partials = vec![ndarray::Array2::<f32>::zeros(d_wp.dim().f()); parts];
    let sum_rows = |(p, dst): (usize, &mut ndarray::Array2<f32>)| {
        let range = s![p * chunk..((p + 1) * chunk).min(rows), ..];
        gemm(
            0.0,
            &mut dst.view_mut(),
            1.0,
            dy.slice(range).t(),
            cols.slice(range),
            Threads::single(),
        )
    };
    if parts == 1 {
        partials.iter_mut().enumerate().try_for_each(sum_rows)?;
    } else {
        partials.par_iter_mut().enumerate().try_for_each(sum_rows)?;
    }
    sum_parts(d_wp, partials.iter().map(|p| p.view()));
    Ok(())
}

fn layout_error(what: &'static str, shape: &[usize]) -> Error {
    Error::value(
        what,
        format!("non-contiguous {shape:?} view"),
        "must be in standard layout",
    )
}

/// A `[B·H·W, C]` (NHWC) matrix seen as logical `[B, C, H, W]`.
pub fn nhwc_view<'a>(
    y: ArrayView2<'a, f32>,
    b: usize,
    h: usize,
    w: usize,
) -> Result<ArrayView4<'a, f32>> {
    let c = y.ncols();
    let y4 = y
        .into_shape_with_order((b, h, w, c))
        .map_err(|_| nhwc_error(c, b, h, w))?;
    Ok(y4.permuted_axes([0, 3, 1, 2]))
}

/// Mutable form of [`nhwc_view`].
pub fn nhwc_view_mut<'a>(
    y: ArrayViewMut2<'a, f32>,
    b: usize,
    h: usize,
    w: usize,
) -> Result<ArrayViewMut4<'a, f32>> {
    let c = y.ncols();
    let y4 = y
        .into_shape_with_order((b, h, w, c))
        .map_err(|_| nhwc_error(c, b, h, w))?;
    Ok(y4.permuted_axes([0, 3, 1, 2]))
}

fn nhwc_error(c: usize, b: usize, h: usize, w: usize) -> Error {
    Error::value(
        "nhwc view",
        format!("?x{c} for b={b} h={h} w={w}"),
        "needs a contiguous [B·H·W, C] matrix",
    )
}

/// The kernel columns `[lo, hi)` of output column `ow` that land inside the image (empty
/// when none do), and the input column of `lo`.
fn valid_cols(g: &Geom, ow: usize) -> (usize, usize, usize) {
    let start = ow * g.s;
    let lo = g.p.saturating_sub(start).min(g.k);
    let hi = (g.w + g.p).saturating_sub(start).min(g.k).max(lo);
    (lo, hi, (start + lo).saturating_sub(g.p))
}

/// The input row of kernel row `i` at output row `oh`, if inside the image.
fn input_row(g: &Geom, oh: usize, i: usize) -> Option<usize> {
    (oh * g.s + i).checked_sub(g.p).filter(|&ih| ih < g.h)
}

/// Fills one image's `OH·OW` rows of `cols` from `x` (logical `[H, W, C]`).
fn im2col_image(g: &Geom, x: ArrayView3<'_, f32>, rows: &mut [f32]) {
    let seg = g.k * g.c;
    let [sh, sw, sc] = [x.strides()[0], x.strides()[1], x.strides()[2]];
    let contiguous = sc == 1 && sw == g.c as isize;
    let xp = x.as_ptr();
    for (r, row) in rows.chunks_exact_mut(g.k * seg).enumerate() {
        let (oh, ow) = (r / g.ow, r % g.ow);
        let (lo, hi, iw) = valid_cols(g, ow);
        for (i, dst) in row.chunks_exact_mut(seg).enumerate() {
            let ih = match input_row(g, oh, i) {
                Some(ih) if hi > lo => ih,
                _ => {
                    dst.fill(0.0);
                    continue;
                }
            };
            dst[..lo * g.c].fill(0.0);
            dst[hi * g.c..].fill(0.0);
            let dst = &mut dst[lo * g.c..hi * g.c];
            // SAFETY: ih < H, and the columns iw..iw + (hi − lo) lie in [0, W) (valid_cols),
            // so every offset below is an element of the view `x`; when `contiguous`, those
            // (hi − lo)·C elements are consecutive in memory.
            unsafe {
                let src = xp.offset(ih as isize * sh + iw as isize * sw);
                if contiguous {
                    std::ptr::copy_nonoverlapping(src, dst.as_mut_ptr(), dst.len());
                } else {
                    for (t, d) in dst.chunks_exact_mut(g.c).enumerate() {
                        for (c, d) in d.iter_mut().enumerate() {
                            *d = *src.offset(t as isize * sw + c as isize * sc);
                        }
                    }
                }
            }
        }
    }
}

/// Scatter-adds one image's `OH·OW` rows of `d_cols` into `dx` (logical `[H, W, C]`,
/// overwritten).
fn col2im_image(g: &Geom, rows: &[f32], mut dx: ArrayViewMut3<'_, f32>) {
    dx.fill(0.0);
    let seg = g.k * g.c;
    let [sh, sw, sc] = [dx.strides()[0], dx.strides()[1], dx.strides()[2]];
    let contiguous = sc == 1 && sw == g.c as isize;
    let xp = dx.as_mut_ptr();
    for (r, row) in rows.chunks_exact(g.k * seg).enumerate() {
        let (oh, ow) = (r / g.ow, r % g.ow);
        let (lo, hi, iw) = valid_cols(g, ow);
        for (i, src) in row.chunks_exact(seg).enumerate() {
            let ih = match input_row(g, oh, i) {
                Some(ih) if hi > lo => ih,
                _ => continue,
            };
            let src = &src[lo * g.c..hi * g.c];
            // SAFETY: the same offsets as in `im2col_image`, within the view `dx`, which is
            // borrowed mutably and written only here.
            unsafe {
                let dst = xp.offset(ih as isize * sh + iw as isize * sw);
                if contiguous {
                    let dst = std::slice::from_raw_parts_mut(dst, src.len());
                    for (d, &v) in dst.iter_mut().zip(src) {
                        *d += v;
                    }
                } else {
                    for (t, s) in src.chunks_exact(g.c).enumerate() {
                        for (c, &v) in s.iter().enumerate() {
                            *dst.offset(t as isize * sw + c as isize * sc) += v;
                        }
                    }
                }
            }
        }
    }
}

/// Each `rows × cols` block of `src` (row-major, one after the other) transposed into the
/// matching `cols × rows` block of `dst`: `dst[b][j][i] = src[b][i][j]`.
fn transpose_rows(src: &[f32], dst: &mut [f32], rows: usize, cols: usize) {
    debug_assert_eq!(src.len(), dst.len());
    let block = rows * cols;
    for (s, d) in src.chunks_exact(block).zip(dst.chunks_exact_mut(block)) {
        for (i, row) in s.chunks_exact(cols).enumerate() {
            for (j, &v) in row.iter().enumerate() {
                d[j * rows + i] = v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{assert_close, numeric_grad, random_array};
    use ndarray::{Array1, Array2, Array4, ArrayD, ShapeBuilder};

    #[test]
    fn patch_order_is_the_index_map_and_inverts() {
        // The Nature CNN's three convs, and a small odd one.
        for (c, o, k) in [(3, 32, 8), (32, 64, 4), (64, 64, 3), (5, 2, 1)] {
            let layer = Conv2d::new(c, o, k, 1, 0);
            let kk = k * k;
            let w = random_array(&[o, c * kk], 41).mapv(|v| v as f32);
            let w: Array2<f32> = w.into_dimensionality().unwrap();
            let want = Array2::from_shape_fn((o, kk * c), |(oi, q)| {
                let (p, ci) = (q / c, q % c);
                w[[oi, ci * kk + p]]
            });
            let mut fast = Array2::<f32>::zeros((o, kk * c));
            layer
                .weight_to_patch_order(w.view(), fast.view_mut())
                .unwrap();
            assert_eq!(fast, want, "C={c} O={o} k={k}");
            // Only row-major weights are taken, with an error naming the tensor otherwise.
            let mut w_f = Array2::<f32>::zeros((o, c * kk).f());
            w_f.assign(&w);
            let mut out = Array2::<f32>::zeros((o, kk * c));
            if o > 1 && c * kk > 1 {
                let err = layer.weight_to_patch_order(w_f.view(), out.view_mut());
                assert!(err.unwrap_err().to_string().contains("conv weight"));
            }
            let mut back = Array2::<f32>::zeros((o, c * kk));
            layer
                .grad_from_patch_order(fast.view(), back.view_mut())
                .unwrap();
            assert_eq!(back, w);
        }
    }

    /// Direct f64 convolution, the reference for the im2col path.
    fn conv_ref(layer: &Conv2d, x: &Array4<f64>, w: &Array4<f64>, b: &Array1<f64>) -> Array4<f64> {
        let (bn, _, h, wd) = x.dim();
        let (oh, ow) = layer.output_hw(h, wd).unwrap();
        let (k, s, p) = (layer.kernel, layer.stride as isize, layer.padding as isize);
        Array4::from_shape_fn((bn, layer.out_channels, oh, ow), |(n, o, y, xx)| {
            let mut acc = b[o];
            for c in 0..layer.in_channels {
                for i in 0..k {
                    for j in 0..k {
                        let ih = y as isize * s + i as isize - p;
                        let iw = xx as isize * s + j as isize - p;
                        if ih >= 0 && iw >= 0 && (ih as usize) < h && (iw as usize) < wd {
                            acc += w[[o, c, i, j]] * x[[n, c, ih as usize, iw as usize]];
                        }
                    }
                }
            }
            acc
        })
    }

    /// `a` (logical NCHW) copied into NHWC storage when `channels_last`, else NCHW storage;
    /// returned as the logical NCHW view's owner and whether to permute.
    fn stored(a: &Array4<f32>, channels_last: bool) -> Array4<f32> {
        if channels_last {
            a.view()
                .permuted_axes([0, 2, 3, 1])
                .as_standard_layout()
                .into_owned()
        } else {
            a.clone()
        }
    }

    fn logical(a: &mut Array4<f32>, channels_last: bool) -> ArrayViewMut4<'_, f32> {
        if channels_last {
            a.view_mut().permuted_axes([0, 3, 1, 2])
        } else {
            a.view_mut()
        }
    }

    fn check_layer(
        layer: Conv2d,
        bn: usize,
        h: usize,
        wd: usize,
        threads: Threads,
        channels_last: bool,
    ) {
        let x: Array4<f64> = random_array(&[bn, layer.in_channels, h, wd], 11)
            .into_dimensionality()
            .unwrap();
        let w: Array4<f64> = random_array(&layer.weight_shape(), 12)
            .into_dimensionality()
            .unwrap();
        let b: Array1<f64> = random_array(&[layer.out_channels], 13)
            .into_dimensionality()
            .unwrap();
        let (oh, ow) = layer.output_hw(h, wd).unwrap();
        let n = bn * oh * ow;
        let (o, kk) = (layer.out_channels, layer.patch_len());
        let g: Array4<f64> = random_array(&[bn, o, oh, ow], 14)
            .into_dimensionality()
            .unwrap();
        let loss = |x: &Array4<f64>, w: &Array4<f64>, b: &Array1<f64>| {
            (conv_ref(&layer, x, w, b) * &g).sum()
        };

        let mut x32 = stored(&x.mapv(|v| v as f32), channels_last);
        let w32 = w.mapv(|v| v as f32).into_shape_with_order((o, kk)).unwrap();
        let mut wp = Array2::<f32>::from_elem((o, kk), f32::NAN);
        layer
            .weight_to_patch_order(w32.view(), wp.view_mut())
            .unwrap();
        let b32 = b.mapv(|v| v as f32);
        let mut cols = Array2::<f32>::from_elem((n, kk), f32::NAN);
        let mut y = Array2::<f32>::from_elem((n, o), f32::NAN);
        layer
            .forward(
                logical(&mut x32, channels_last).view(),
                wp.view(),
                Some(b32.view()),
                cols.view_mut(),
                y.view_mut(),
                threads,
            )
            .unwrap();
        let y4 = nhwc_view(y.view(), bn, oh, ow).unwrap();
        assert_close(
            "y",
            &y4.mapv(f64::from).into_dyn(),
            &conv_ref(&layer, &x, &w, &b).into_dyn(),
            1e-5,
        );

        // dy in NHWC storage, from the NCHW upstream gradient g.
        let mut dy = Array2::<f32>::zeros((n, o));
        nhwc_view_mut(dy.view_mut(), bn, oh, ow)
            .unwrap()
            .assign(&g.mapv(|v| v as f32));
        let mut d_cols = Array2::<f32>::zeros((n, kk));
        let mut dx_store = stored(
            &Array4::<f32>::from_elem((bn, layer.in_channels, h, wd), f32::NAN),
            channels_last,
        );
        let mut dwp = Array2::<f32>::from_elem((o, kk), f32::NAN);
        let mut db = Array1::<f32>::from_elem(o, f32::NAN);
        layer
            .backward(
                [bn, layer.in_channels, h, wd],
                cols.view(),
                wp.view(),
                dy.view(),
                Some(ConvInputGrad {
                    d_cols: d_cols.view_mut(),
                    dx: logical(&mut dx_store, channels_last),
                }),
                dwp.view_mut(),
                Some(db.view_mut()),
                threads,
            )
            .unwrap();
        let mut dw = Array2::<f32>::from_elem((o, kk), f32::NAN);
        layer
            .grad_from_patch_order(dwp.view(), dw.view_mut())
            .unwrap();

        let num_dx = numeric_grad(&x.clone().into_dyn(), |xp: &ArrayD<f64>| {
            loss(&xp.clone().into_dimensionality().unwrap(), &w, &b)
        });
        let num_dw = numeric_grad(&w.clone().into_dyn(), |wp: &ArrayD<f64>| {
            loss(&x, &wp.clone().into_dimensionality().unwrap(), &b)
        });
        let num_db = numeric_grad(&b.clone().into_dyn(), |bp: &ArrayD<f64>| {
            loss(&x, &w, &bp.clone().into_dimensionality().unwrap())
        });
        let dx_nchw = logical(&mut dx_store, channels_last).mapv(f64::from);
        assert_close("dx", &dx_nchw.into_dyn(), &num_dx, 1e-4);
        let dw4 = dw
            .mapv(f64::from)
            .into_shape_with_order(layer.weight_shape().to_vec())
            .unwrap();
        assert_close("dW", &dw4, &num_dw, 1e-4);
        assert_close("db", &db.mapv(f64::from).into_dyn(), &num_db, 1e-4);
    }

    #[test]
    fn gradients_match_finite_differences() {
        for channels_last in [true, false] {
            let check =
                |layer, bn, h, w, threads| check_layer(layer, bn, h, w, threads, channels_last);
            check(Conv2d::new(2, 3, 3, 1, 0), 2, 6, 5, Threads::single());
            check(Conv2d::new(3, 2, 4, 2, 0), 2, 9, 10, Threads::single());
            check(Conv2d::new(2, 2, 3, 2, 1), 1, 7, 6, Threads::new(2));
            check(Conv2d::new(1, 2, 8, 4, 0), 1, 16, 16, Threads::new(2));
            check(Conv2d::new(2, 1, 3, 3, 2), 2, 5, 5, Threads::single());
            check(Conv2d::new(3, 2, 3, 2, 3), 3, 4, 5, Threads::new(2));
        }
    }

    #[test]
    fn blocked_passes_match_the_whole_batch() {
        let layer = Conv2d::new(3, 4, 4, 2, 1);
        let (bn, h) = (5, 9);
        let (oh, ow) = layer.output_hw(h, h).unwrap();
        let n = bn * oh * ow;
        let x = random_array(&[bn, h, h, 3], 31).mapv(|v| v as f32);
        let x = x.view().into_dimensionality::<ndarray::Ix4>().unwrap();
        let x = x.permuted_axes([0, 3, 1, 2]);
        let wp = random_array(&[4, layer.patch_len()], 32).mapv(|v| v as f32);
        let wp = wp.view().into_dimensionality::<ndarray::Ix2>().unwrap();
        let dy = random_array(&[n, 4], 33).mapv(|v| v as f32);
        let dy = dy.view().into_dimensionality::<ndarray::Ix2>().unwrap();
        let bias = Array1::from_vec(vec![0.5f32, -0.25, 0.0, 1.0]);
        let t = Threads::single();
        let mut whole = Array2::<f32>::from_elem((n, 4), f32::NAN);
        let mut cols = Array2::<f32>::zeros((n, layer.patch_len()));
        layer
            .forward(
                x,
                wp,
                Some(bias.view()),
                cols.view_mut(),
                whole.view_mut(),
                t,
            )
            .unwrap();
        let mut d_wp = Array2::<f32>::zeros(wp.dim());
        let mut d_cols = Array2::<f32>::zeros(cols.dim());
        let mut dx = Array4::<f32>::zeros((bn, 3, h, h));
        let input_grad = ConvInputGrad {
            d_cols: d_cols.view_mut(),
            dx: dx.view_mut(),
        };
        let x_shape = [bn, 3, h, h];
        layer
            .backward(
                x_shape,
                cols.view(),
                wp,
                dy,
                Some(input_grad),
                d_wp.view_mut(),
                None,
                t,
            )
            .unwrap();
        let close = |what, a: &Array2<f32>, b: &Array2<f32>| {
            // Not bit for bit: `gemm` may order a sum differently for a shorter product.
            assert_close(
                what,
                &a.mapv(f64::from).into_dyn(),
                &b.mapv(f64::from).into_dyn(),
                1e-5,
            )
        };
        // Blocks of 2 images (the last part's last block holds one), on one thread and two.
        let image_bytes = oh * ow * layer.patch_len() * std::mem::size_of::<f32>();
        for threads in [Threads::single(), Threads::new(2)] {
            let mut scratch = Vec::new();
            let mut blocked = Array2::<f32>::from_elem((n, 4), f32::NAN);
            layer
                .forward_in_blocks(
                    x,
                    wp,
                    Some(bias.view()),
                    blocked.view_mut(),
                    2 * image_bytes,
                    &mut scratch,
                    threads,
                )
                .unwrap();
            close("blocked y", &blocked, &whole);
            let mut blocked_dwp = Array2::<f32>::from_elem(wp.dim(), f32::NAN);
            let mut blocked_dx = Array4::<f32>::from_elem((bn, 3, h, h), f32::NAN);
            let mut db = Array1::<f32>::from_elem(4, f32::NAN);
            layer
                .backward_in_blocks(
                    x,
                    wp,
                    dy,
                    Some(blocked_dx.view_mut()),
                    blocked_dwp.view_mut(),
                    Some(db.view_mut()),
                    4 * image_bytes,
                    &mut scratch,
                    threads,
                )
                .unwrap();
            close("blocked dWp", &blocked_dwp, &d_wp);
            assert_close(
                "blocked dx",
                &blocked_dx.mapv(f64::from).into_dyn(),
                &dx.mapv(f64::from).into_dyn(),
                1e-5,
            );
            assert_close(
                "blocked db",
                &db.mapv(f64::from).into_dyn(),
                &dy.sum_axis(Axis(0)).mapv(f64::from).into_dyn(),
                1e-5,
            );
        }
        let mut bad = Array2::<f32>::zeros((n + 1, 4));
        let err = layer
            .forward_in_blocks(x, wp, None, bad.view_mut(), 1, &mut Vec::new(), t)
            .unwrap_err();
        assert!(err.to_string().contains("conv output"), "{err}");
    }

    #[test]
    fn weight_gradient_split_over_threads_matches_one_thread() {
        let layer = Conv2d::new(3, 4, 3, 1, 0);
        let (bn, h) = (3, 20);
        let (oh, ow) = layer.output_hw(h, h).unwrap();
        let n = bn * oh * ow;
        assert!(n >= 2 * MIN_ROWS_PER_THREAD, "the case must split");
        let cols = random_array(&[n, layer.patch_len()], 21).mapv(|v| v as f32);
        let dy = random_array(&[n, layer.out_channels], 22).mapv(|v| v as f32);
        let dims = (layer.out_channels, layer.patch_len());
        let grad = |threads| {
            let mut d_wp = Array2::<f32>::from_elem(dims, f32::NAN);
            weight_grad(
                dy.view().into_dimensionality().unwrap(),
                cols.view().into_dimensionality().unwrap(),
                d_wp.view_mut(),
                threads,
            )
            .unwrap();
            d_wp.mapv(f64::from).into_dyn()
        };
        assert_close(
            "split dW",
            &grad(Threads::new(2)),
            &grad(Threads::single()),
            1e-5,
        );
    }

    #[test]
    fn nature_cnn_output_sizes() {
        assert_eq!(
            Conv2d::new(3, 32, 8, 4, 0).output_hw(64, 64).unwrap(),
            (15, 15)
        );
        assert_eq!(
            Conv2d::new(32, 64, 4, 2, 0).output_hw(15, 15).unwrap(),
            (6, 6)
        );
        assert_eq!(
            Conv2d::new(64, 64, 3, 1, 0).output_hw(6, 6).unwrap(),
            (4, 4)
        );
    }

    #[test]
    fn bad_geometry_is_an_error() {
        assert!(Conv2d::new(1, 1, 3, 0, 0).output_hw(5, 5).is_err());
        assert!(Conv2d::new(1, 1, 7, 1, 0).output_hw(5, 5).is_err());
        let x = Array4::<f32>::zeros((1, 2, 5, 5));
        let mut cols = Array2::<f32>::zeros((9, 9));
        assert!(
            Conv2d::new(1, 1, 3, 1, 0)
                .im2col(x.view(), cols.view_mut(), Threads::single())
                .is_err()
        );
    }
}
