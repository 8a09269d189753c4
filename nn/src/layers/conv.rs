//! 2-D convolution (square kernel, stride, zero padding, no dilation, one group) as im2col
//! followed by one GEMM over the whole batch.
//!
//! ```text
//! cols[(c,i,j), (b,oh,ow)] = x[b, c, oh·s + i − p, ow·s + j − p]   (0 outside the image)
//! y[o, (b,oh,ow)]          = Σ_K W[o, K] · cols[K, (b,oh,ow)] + bias[o]
//! backward: dW = dy·colsᵀ,  db = Σ dy,  dcols = Wᵀ·dy,  dx = col2im(dcols)  (scatter-add)
//! ```
//! The output is laid out `[O, B·OH·OW]`, i.e. channel-major "CNHW" storage; [`cnhw_view`]
//! gives it back as a logical NCHW view, which is what the next conv layer and
//! [`crate::layers::flatten_nchw`] read. The input may be any logical NCHW view.
//!
//! The weight is PyTorch's `[O, C, kh, kw]` flattened to `[O, C·kh·kw]` (row-major), which is
//! the order of the `(c,i,j)` rows of `cols`.

use ndarray::{
    ArrayView1, ArrayView2, ArrayView3, ArrayView4, ArrayViewMut2, ArrayViewMut3, ArrayViewMut4,
    Axis, Zip,
};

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

/// The input-gradient outputs of [`Conv2d::backward`]: a `[C·k·k, B·OH·OW]` scratch matrix
/// (standard layout) and the logical NCHW `dx` it is scattered into (overwritten).
pub struct ConvInputGrad<'a> {
    /// Scratch for `Wᵀ·dy`.
    pub d_cols: ArrayViewMut2<'a, f32>,
    /// The input gradient, logical `[B, C, H, W]`.
    pub dx: ArrayViewMut4<'a, f32>,
}

#[derive(Debug, Clone, Copy)]
struct Geom {
    b: usize,
    h: usize,
    w: usize,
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

    /// The fan-in `C·k·k`, also the width of a flattened weight row.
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

    /// `y ← W·im2col(x) + b`, keeping `cols` for the backward pass.
    ///
    /// `x`: logical `[B, C, H, W]`; `weight`: `[O, C·k·k]`; `cols`: `[C·k·k, B·OH·OW]` in
    /// standard layout; `y`: `[O, B·OH·OW]`.
    pub fn forward(
        &self,
        x: ArrayView4<'_, f32>,
        weight: ArrayView2<'_, f32>,
        bias: Option<ArrayView1<'_, f32>>,
        mut cols: ArrayViewMut2<'_, f32>,
        mut y: ArrayViewMut2<'_, f32>,
        threads: Threads,
    ) -> Result<()> {
        let g = self.geometry(x.shape())?;
        let n = g.b * g.oh * g.ow;
        check_shape(
            "conv weight",
            weight.shape(),
            &[self.out_channels, self.patch_len()],
        )?;
        check_shape("conv output", y.shape(), &[self.out_channels, n])?;
        self.im2col(x, cols.view_mut(), threads)?;
        let alpha = match bias {
            Some(b) => {
                check_shape("conv bias", b.shape(), &[self.out_channels])?;
                for (mut row, &bo) in y.axis_iter_mut(Axis(0)).zip(b.iter()) {
                    row.fill(bo);
                }
                1.0
            }
            None => 0.0,
        };
        gemm(alpha, &mut y, 1.0, weight, cols.view(), threads)
    }

    /// `dW ← dy·colsᵀ`, `db ← Σ dy` (when asked for) and, when `input_grad` is given,
    /// `dx ← col2im(Wᵀ·dy)`. `x_shape` is the forward input's `[B, C, H, W]`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        x_shape: [usize; 4],
        cols: ArrayView2<'_, f32>,
        weight: ArrayView2<'_, f32>,
        dy: ArrayView2<'_, f32>,
        input_grad: Option<ConvInputGrad<'_>>,
        mut d_weight: ArrayViewMut2<'_, f32>,
        d_bias: Option<ndarray::ArrayViewMut1<'_, f32>>,
        threads: Threads,
    ) -> Result<()> {
        let g = self.geometry(&x_shape)?;
        let n = g.b * g.oh * g.ow;
        let kk = self.patch_len();
        check_shape("conv cols", cols.shape(), &[kk, n])?;
        check_shape("conv weight", weight.shape(), &[self.out_channels, kk])?;
        check_shape("conv d_output", dy.shape(), &[self.out_channels, n])?;
        check_shape("conv d_weight", d_weight.shape(), &[self.out_channels, kk])?;
        gemm(0.0, &mut d_weight, 1.0, dy, cols.t(), threads)?;
        if let Some(mut db) = d_bias {
            check_shape("conv d_bias", db.shape(), &[self.out_channels])?;
            for (d, row) in db.iter_mut().zip(dy.axis_iter(Axis(0))) {
                *d = row.sum();
            }
        }
        if let Some(ConvInputGrad { mut d_cols, dx }) = input_grad {
            check_shape("conv d_cols", d_cols.shape(), &[kk, n])?;
            check_shape("conv d_input", dx.shape(), &x_shape)?;
            gemm(0.0, &mut d_cols, 1.0, weight.t(), dy, threads)?;
            self.col2im(d_cols.view(), dx, threads)?;
        }
        Ok(())
    }

    /// `cols ← im2col(x)`; `x` logical `[B, C, H, W]`, `cols` `[C·k·k, B·OH·OW]` standard layout.
    pub fn im2col(
        &self,
        x: ArrayView4<'_, f32>,
        cols: ArrayViewMut2<'_, f32>,
        threads: Threads,
    ) -> Result<()> {
        let g = self.geometry(x.shape())?;
        check_shape(
            "conv cols",
            cols.shape(),
            &[self.patch_len(), g.b * g.oh * g.ow],
        )?;
        if !cols.is_standard_layout() {
            return Err(Error::value(
                "conv cols",
                "non-contiguous view",
                "must be in standard layout",
            ));
        }
        let n = g.b * g.oh * g.ow;
        let mut cols3 = cols
            .into_shape_with_order((self.in_channels, g.k * g.k, n))
            .expect("standard layout was checked");
        let zip = Zip::from(cols3.axis_iter_mut(Axis(0))).and(x.axis_iter(Axis(1)));
        if threads.is_parallel() {
            zip.par_for_each(|rows, xc| im2col_channel(&g, xc, rows));
        } else {
            zip.for_each(|rows, xc| im2col_channel(&g, xc, rows));
        }
        Ok(())
    }

    /// `dx ← col2im(d_cols)`: each column entry is added back to the input pixel it was read
    /// from (overwrites `dx`).
    pub fn col2im(
        &self,
        d_cols: ArrayView2<'_, f32>,
        mut dx: ArrayViewMut4<'_, f32>,
        threads: Threads,
    ) -> Result<()> {
        let g = self.geometry(dx.shape())?;
        check_shape(
            "conv d_cols",
            d_cols.shape(),
            &[self.patch_len(), g.b * g.oh * g.ow],
        )?;
        if !d_cols.is_standard_layout() {
            return Err(Error::value(
                "conv d_cols",
                "non-contiguous view",
                "must be in standard layout",
            ));
        }
        // Channels own disjoint parts of dx, so they can be scattered in parallel.
        let n = g.b * g.oh * g.ow;
        let d_cols3 = d_cols
            .into_shape_with_order((self.in_channels, g.k * g.k, n))
            .expect("standard layout was checked");
        let zip = Zip::from(d_cols3.axis_iter(Axis(0))).and(dx.axis_iter_mut(Axis(1)));
        if threads.is_parallel() {
            zip.par_for_each(|rows, dxc| col2im_channel(&g, rows, dxc));
        } else {
            zip.for_each(|rows, dxc| col2im_channel(&g, rows, dxc));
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
            b,
            h,
            w,
            oh,
            ow,
            k: self.kernel,
            s: self.stride,
            p: self.padding,
        })
    }
}

/// A `[C, B·H·W]` (CNHW) matrix seen as logical `[B, C, H, W]`.
pub fn cnhw_view<'a>(
    y: ArrayView2<'a, f32>,
    b: usize,
    h: usize,
    w: usize,
) -> Result<ArrayView4<'a, f32>> {
    let c = y.nrows();
    let y4 = y.into_shape_with_order((c, b, h, w)).map_err(|_| {
        Error::value(
            "cnhw view",
            format!("{c}x? for b={b} h={h} w={w}"),
            "needs a contiguous [C, B·H·W] matrix",
        )
    })?;
    Ok(y4.permuted_axes([1, 0, 2, 3]))
}

/// Mutable form of [`cnhw_view`].
pub fn cnhw_view_mut<'a>(
    y: ArrayViewMut2<'a, f32>,
    b: usize,
    h: usize,
    w: usize,
) -> Result<ArrayViewMut4<'a, f32>> {
    let c = y.nrows();
    let y4 = y.into_shape_with_order((c, b, h, w)).map_err(|_| {
        Error::value(
            "cnhw view",
            format!("{c}x? for b={b} h={h} w={w}"),
            "needs a contiguous [C, B·H·W] matrix",
        )
    })?;
    Ok(y4.permuted_axes([1, 0, 2, 3]))
}

/// The output columns `[lo, hi)` whose input column `ow·s + j − p` lies inside `[0, w)`.
fn valid_range(g: &Geom, j: usize) -> (usize, usize) {
    let lo = if g.p > j { (g.p - j).div_ceil(g.s) } else { 0 };
    let hi = if g.w + g.p > j {
        (g.w + g.p - j).div_ceil(g.s).min(g.ow)
    } else {
        0
    };
    (lo.min(hi), hi)
}

/// Fills the `k·k` rows of one input channel. `xc`: `[B, H, W]`, `rows`: `[k·k, B·OH·OW]`.
fn im2col_channel(g: &Geom, xc: ArrayView3<'_, f32>, mut rows: ArrayViewMut2<'_, f32>) {
    let [sb, sh, sw] = [xc.strides()[0], xc.strides()[1], xc.strides()[2]];
    let xp = xc.as_ptr();
    for i in 0..g.k {
        for j in 0..g.k {
            let (lo, hi) = valid_range(g, j);
            let mut row = rows.row_mut(i * g.k + j);
            let row = row
                .as_slice_mut()
                .expect("rows of a standard-layout matrix are contiguous");
            // Nested chunks (image b, output row oh) rather than a div/mod per row chunk:
            // the chunks are short (OW = 15, 6, 4 in the Nature CNN).
            for (b, image) in row.chunks_exact_mut(g.oh * g.ow).enumerate() {
                for (oh, dst) in image.chunks_exact_mut(g.ow).enumerate() {
                    let ih = (oh * g.s + i) as isize - g.p as isize;
                    if ih < 0 || ih >= g.h as isize {
                        dst.fill(0.0);
                        continue;
                    }
                    dst[..lo].fill(0.0);
                    dst[hi..].fill(0.0);
                    let iw0 = (lo * g.s + j) as isize - g.p as isize;
                    // SAFETY: b < B and 0 ≤ ih < H, and for ow in [lo, hi) the column
                    // iw = iw0 + (ow − lo)·s lies in [0, W) (valid_range), so every offset is
                    // an element of the view `xc`.
                    unsafe {
                        let base = xp.offset(b as isize * sb + ih * sh + iw0 * sw);
                        let step = g.s as isize * sw;
                        for (t, d) in dst[lo..hi].iter_mut().enumerate() {
                            *d = *base.offset(t as isize * step);
                        }
                    }
                }
            }
        }
    }
}

/// Scatter-adds the `k·k` rows of one channel into `dxc` (`[B, H, W]`, overwritten).
fn col2im_channel(g: &Geom, rows: ArrayView2<'_, f32>, mut dxc: ArrayViewMut3<'_, f32>) {
    dxc.fill(0.0);
    let [sb, sh, sw] = [dxc.strides()[0], dxc.strides()[1], dxc.strides()[2]];
    let xp = dxc.as_mut_ptr();
    for i in 0..g.k {
        for j in 0..g.k {
            let (lo, hi) = valid_range(g, j);
            let row = rows.row(i * g.k + j);
            let row = row
                .to_slice()
                .expect("rows of a standard-layout matrix are contiguous");
            for (b, image) in row.chunks_exact(g.oh * g.ow).enumerate() {
                for (oh, src) in image.chunks_exact(g.ow).enumerate() {
                    let ih = (oh * g.s + i) as isize - g.p as isize;
                    if ih < 0 || ih >= g.h as isize {
                        continue;
                    }
                    let iw0 = (lo * g.s + j) as isize - g.p as isize;
                    // SAFETY: same index bounds as in `im2col_channel`; `dxc` is borrowed
                    // mutably and only this call writes to it.
                    unsafe {
                        let base = xp.offset(b as isize * sb + ih * sh + iw0 * sw);
                        let step = g.s as isize * sw;
                        for (t, s) in src[lo..hi].iter().enumerate() {
                            *base.offset(t as isize * step) += *s;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{assert_close, numeric_grad, random_array};
    use ndarray::{Array1, Array2, Array4, ArrayD};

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

    fn check_layer(layer: Conv2d, bn: usize, h: usize, wd: usize, threads: Threads) {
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
        let g: Array4<f64> = random_array(&[bn, layer.out_channels, oh, ow], 14)
            .into_dimensionality()
            .unwrap();
        let loss = |x: &Array4<f64>, w: &Array4<f64>, b: &Array1<f64>| {
            (conv_ref(&layer, x, w, b) * &g).sum()
        };

        let x32 = x.mapv(|v| v as f32);
        let w32 = w
            .mapv(|v| v as f32)
            .into_shape_with_order((layer.out_channels, layer.patch_len()))
            .unwrap();
        let b32 = b.mapv(|v| v as f32);
        let mut cols = Array2::<f32>::zeros((layer.patch_len(), n));
        let mut y = Array2::<f32>::zeros((layer.out_channels, n));
        layer
            .forward(
                x32.view(),
                w32.view(),
                Some(b32.view()),
                cols.view_mut(),
                y.view_mut(),
                threads,
            )
            .unwrap();
        let y4 = cnhw_view(y.view(), bn, oh, ow).unwrap();
        assert_close(
            "y",
            &y4.mapv(f64::from).into_dyn(),
            &conv_ref(&layer, &x, &w, &b).into_dyn(),
            1e-5,
        );

        // dy in CNHW storage, from the NCHW upstream gradient g.
        let mut dy = Array2::<f32>::zeros((layer.out_channels, n));
        cnhw_view_mut(dy.view_mut(), bn, oh, ow)
            .unwrap()
            .assign(&g.mapv(|v| v as f32));
        let mut d_cols = Array2::<f32>::zeros((layer.patch_len(), n));
        // dx stored NHWC to exercise a non-standard logical NCHW view.
        let mut dx_store = Array4::<f32>::from_elem((bn, h, wd, layer.in_channels), f32::NAN);
        let dx = dx_store.view_mut().permuted_axes([0, 3, 1, 2]);
        let mut dw = Array2::<f32>::zeros((layer.out_channels, layer.patch_len()));
        let mut db = Array1::<f32>::zeros(layer.out_channels);
        layer
            .backward(
                [bn, layer.in_channels, h, wd],
                cols.view(),
                w32.view(),
                dy.view(),
                Some(ConvInputGrad {
                    d_cols: d_cols.view_mut(),
                    dx,
                }),
                dw.view_mut(),
                Some(db.view_mut()),
                threads,
            )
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
        let dx_nchw = dx_store.view().permuted_axes([0, 3, 1, 2]).mapv(f64::from);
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
        check_layer(Conv2d::new(2, 3, 3, 1, 0), 2, 6, 5, Threads::single());
        check_layer(Conv2d::new(3, 2, 4, 2, 0), 2, 9, 10, Threads::single());
        check_layer(Conv2d::new(2, 2, 3, 2, 1), 1, 7, 6, Threads::new(2));
        check_layer(Conv2d::new(1, 2, 8, 4, 0), 1, 16, 16, Threads::new(2));
        check_layer(Conv2d::new(2, 1, 3, 3, 2), 2, 5, 5, Threads::single());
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
