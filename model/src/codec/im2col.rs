//! im2col for the conv VAE: `[B, C, H, W]` -> `[B, C*k*k, OH*OW]`, so a
//! convolution is one matmul of the flattened weight `[O, C*k*k]` with it and
//! the result is already NCHW (`[B, O, OH*OW]`).
//!
//! Why a kernel of our own: candle's CPU `conv2d` builds its im2col tiles one
//! element at a time with bounds checks and a strided write, after an NCHW ->
//! NHWC copy; at this VAE's shapes (16-64 channels, 8-64 pixels a side) that
//! gather, not the gemm, was the encoder's time (41-59 ms for 3 frames against
//! 7-10 ms for PyTorch eager). Here every row of the column matrix (one input
//! channel, one kernel tap) is a shifted copy of an input plane: for stride 1
//! each output row is one `copy_from_slice`, and the zero padding is the
//! untouched part of a zeroed buffer.
//!
//! The op is differentiable (its backward, col2im, adds every column back
//! onto its input pixel), so training and inference run the same function.
//! On non-CPU devices and non-f32 tensors [`im2col`] falls back to
//! [`im2col_composed`], the same matrix from one `index_select` gather (its
//! backward is one `index_add`); the tests compare the two.

use candle_core::{bail, CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};

use crate::kernels::f32_data;

/// Geometry of one im2col: square kernel `k`, stride `s`, zero padding `p`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Im2ColParams {
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl Im2ColParams {
    /// Output size along a side of `n` input pixels.
    fn out_len(&self, n: usize) -> Result<usize> {
        let padded = n + 2 * self.padding;
        if self.stride == 0 || padded < self.kernel {
            bail!("im2col: side {n} with padding {} is smaller than kernel {} (or stride 0)", self.padding, self.kernel)
        }
        Ok((padded - self.kernel) / self.stride + 1)
    }

    /// For kernel offset `d` along a side of `n` input pixels with `on`
    /// outputs: the output range whose input index `o*s + d - p` is inside
    /// `0..n`, as `(first, end)`.
    fn valid_range(&self, d: usize, n: usize, on: usize) -> (usize, usize) {
        let (s, p) = (self.stride, self.padding);
        // o*s + d >= p  <=>  o >= ceil((p - d) / s)
        let first = if d >= p { 0 } else { (p - d).div_ceil(s) };
        // o*s + d - p < n  <=>  o*s < n + p - d
        let end = if n + p <= d { 0 } else { (n + p - d).div_ceil(s) };
        (first.min(on), end.min(on).max(first.min(on)))
    }
}

/// Visits every (column row, output row) segment of the im2col of one
/// `[C, H, W]` image: `f(input offset of the first valid pixel, column
/// offset of the first valid output, number of valid outputs)`; pixels
/// between consecutive outputs are `stride` apart in the input.
fn for_each_segment(p: Im2ColParams, c: usize, h: usize, w: usize, oh: usize, ow: usize, mut f: impl FnMut(usize, usize, usize)) {
    let k = p.kernel;
    let x_ranges: Vec<(usize, usize)> = (0..k).map(|dx| p.valid_range(dx, w, ow)).collect();
    for ci in 0..c {
        for dy in 0..k {
            let (oy0, oy1) = p.valid_range(dy, h, oh);
            for (dx, &(ox0, ox1)) in x_ranges.iter().enumerate() {
                if ox0 == ox1 {
                    continue;
                }
                let row = (ci * k + dy) * k + dx;
                for oy in oy0..oy1 {
                    let iy = oy * p.stride + dy - p.padding;
                    let ix = ox0 * p.stride + dx - p.padding;
                    f(ci * h * w + iy * w + ix, (row * oh + oy) * ow + ox0, ox1 - ox0);
                }
            }
        }
    }
}

struct Im2Col(Im2ColParams);

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "worldfly-im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(storage, layout, self.name())?;
        let (b, c, h, w) = layout.shape().dims4()?;
        let p = self.0;
        let (oh, ow) = (p.out_len(h)?, p.out_len(w)?);
        let k2 = p.kernel * p.kernel;
        let (in_img, out_img) = (c * h * w, c * k2 * oh * ow);
        let mut cols = vec![0f32; b * out_img];
        for (xi, ci) in x.chunks_exact(in_img).zip(cols.chunks_exact_mut(out_img)) {
            for_each_segment(p, c, h, w, oh, ow, |src, dst, n| {
                let out = &mut ci[dst..dst + n];
                if p.stride == 1 {
                    out.copy_from_slice(&xi[src..src + n]);
                } else {
                    for (j, o) in out.iter_mut().enumerate() {
                        *o = xi[src + j * p.stride];
                    }
                }
            });
        }
        Ok((CpuStorage::F32(cols), Shape::from((b, c * k2, oh * ow))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (_, c, h, w) = arg.dims4()?;
        Ok(Some(grad_res.contiguous()?.apply_op1_no_bwd(&Col2Im { params: self.0, c, h, w })?))
    }
}

/// The adjoint of [`Im2Col`]: `[B, C*k*k, OH*OW]` -> `[B, C, H, W]`, every
/// column entry added onto the input pixel it was copied from.
struct Col2Im {
    params: Im2ColParams,
    c: usize,
    h: usize,
    w: usize,
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "worldfly-col2im"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_data(storage, layout, self.name())?;
        let Self { params: p, c, h, w } = *self;
        let (b, rows, cols) = layout.shape().dims3()?;
        let (oh, ow) = (p.out_len(h)?, p.out_len(w)?);
        if rows != c * p.kernel * p.kernel || cols != oh * ow {
            bail!("col2im: gradient {:?} does not match a [{b}, {c}, {h}, {w}] input", layout.shape())
        }
        let (in_img, out_img) = (c * h * w, rows * cols);
        let mut dx = vec![0f32; b * in_img];
        for (gi, di) in g.chunks_exact(out_img).zip(dx.chunks_exact_mut(in_img)) {
            for_each_segment(p, c, h, w, oh, ow, |src, dst, n| {
                for (j, &v) in gi[dst..dst + n].iter().enumerate() {
                    di[src + j * p.stride] += v;
                }
            });
        }
        Ok((CpuStorage::F32(dx), Shape::from((b, c, h, w))))
    }
}

/// im2col of `x` `[B, C, H, W]` -> `[B, C*k*k, OH*OW]`, rows ordered
/// `(channel, kernel row, kernel column)` like a conv weight `[O, C, k, k]`
/// flattened to `[O, C*k*k]`. Differentiable.
pub fn im2col(x: &Tensor, p: Im2ColParams) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        x.contiguous()?.apply_op1(Im2Col(p))
    } else {
        im2col_composed(x, p)
    }
}

/// The same matrix from candle ops: zero-pad, then one `index_select`
/// gather of every tap (backward: one `index_add`).
pub fn im2col_composed(x: &Tensor, p: Im2ColParams) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (oh, ow) = (p.out_len(h)?, p.out_len(w)?);
    let (k, s, pad) = (p.kernel, p.stride, p.padding);
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    let xp = x.pad_with_zeros(2, pad, pad)?.pad_with_zeros(3, pad, pad)?.reshape((b, c, hp * wp))?;
    let mut idx = Vec::with_capacity(k * k * oh * ow);
    for dy in 0..k {
        for dx in 0..k {
            for oy in 0..oh {
                for ox in 0..ow {
                    idx.push(((oy * s + dy) * wp + ox * s + dx) as u32);
                }
            }
        }
    }
    let idx = Tensor::from_vec(idx, k * k * oh * ow, x.device())?;
    xp.index_select(&idx, 2)?.reshape((b, c * k * k, oh * ow))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn input(shape: (usize, usize, usize, usize)) -> Tensor {
        let n = shape.0 * shape.1 * shape.2 * shape.3;
        let v: Vec<f32> = (0..n).map(|i| ((i * 7919) % 1013) as f32 / 1013.0 - 0.5).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    const CASES: [(usize, usize, usize); 4] = [(3, 1, 1), (3, 2, 1), (1, 2, 0), (5, 1, 2)];

    #[test]
    fn kernel_matches_the_gather_for_every_geometry() {
        for (kernel, stride, padding) in CASES {
            let p = Im2ColParams { kernel, stride, padding };
            for shape in [(2, 3, 8, 8), (1, 2, 7, 5), (1, 1, 2, 3)] {
                let x = input(shape);
                let (Ok(fast), Ok(slow)) = (im2col(&x, p), im2col_composed(&x, p)) else {
                    // Both refuse kernels larger than the padded input.
                    assert!(im2col(&x, p).is_err() && shape.2.min(shape.3) + 2 * padding < kernel);
                    continue;
                };
                assert_eq!(fast.dims(), slow.dims(), "{p:?} {shape:?}");
                let diff = (fast - slow).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert_eq!(diff, 0.0, "{p:?} {shape:?}");
            }
        }
    }

    #[test]
    fn matmul_with_the_columns_is_candles_conv2d() {
        let x = input((2, 3, 9, 9));
        let wv: Vec<f32> = (0..4 * 3 * 9).map(|i| ((i * 31) % 17) as f32 / 17.0 - 0.5).collect();
        let weight = Tensor::from_vec(wv, (4, 3, 3, 3), &Device::Cpu).unwrap();
        for stride in [1, 2] {
            let p = Im2ColParams { kernel: 3, stride, padding: 1 };
            let cols = im2col(&x, p).unwrap();
            let y = weight.reshape((4, 27)).unwrap().broadcast_matmul(&cols).unwrap();
            let reference = x.conv2d(&weight, 1, stride, 1, 1).unwrap();
            let y = y.reshape(reference.dims()).unwrap();
            let diff = (y - reference).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "stride {stride}: {diff}");
        }
    }

    #[test]
    fn backward_matches_the_gathers_backward() {
        for (kernel, stride, padding) in CASES {
            let p = Im2ColParams { kernel, stride, padding };
            let x = Var::from_tensor(&input((2, 3, 8, 6))).unwrap();
            let n = 2 * 3 * kernel * kernel * p.out_len(8).unwrap() * p.out_len(6).unwrap();
            let weights: Vec<f32> = (0..n).map(|i| ((i * 13) % 29) as f32 - 14.0).collect();
            let grads = |cols: Tensor| {
                let wt = Tensor::from_vec(weights.clone(), cols.dims(), &Device::Cpu).unwrap();
                let g = (cols * wt).unwrap().sum_all().unwrap().backward().unwrap();
                g.get(x.as_tensor()).unwrap().clone()
            };
            let fast = grads(im2col(x.as_tensor(), p).unwrap());
            let slow = grads(im2col_composed(x.as_tensor(), p).unwrap());
            let diff = (fast - slow).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(diff, 0.0, "{p:?}");
        }
    }
}
