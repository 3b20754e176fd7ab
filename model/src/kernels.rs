//! Fused CPU kernels, with their backward passes, for the three elementwise
//! blocks that dominated a training step after the matmuls: softmax over the
//! last dim, layer norm without affine over the last dim, and tanh-GELU.
//!
//! Why: composed from candle ops each of them is 5-10 full passes over the
//! tensor forward and about twice that backward (every intermediate is a new
//! tensor, every broadcast a reduction in the backward pass); perf of the
//! `small` WorldFly training step put ~40 % of its time there. Fused, each is
//! one pass forward (two for the norm's statistics, within a row that sits
//! in L1) and one backward.
//!
//! Why not candle's own fused `softmax_last_dim` / `layer_norm`: they have no
//! backward pass (see `shared/reference/toolchain-notes.md`), and at this
//! model's shapes they measured slower than the composed ops.
//!
//! Every kernel here has a `bwd`, so gradients flow; on non-CPU devices and
//! non-f32 tensors the functions fall back to the composed candle ops (the
//! CUDA build stays correct, just without the fusion). The composed forms
//! are kept in this module as the reference the tests compare with.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, D};

/// `2 sqrt(2 / pi)`: tanh-GELU is `x * sigmoid(GELU_K (x + GELU_C x^3))`.
const GELU_K: f32 = 1.595_769_2;
const GELU_C: f32 = 0.044_715;

fn fused_ok(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32 && x.rank() >= 1 && x.dim(D::Minus1).map(|d| d > 0).unwrap_or(false)
}

/// `op` on a contiguous copy of `x` where the fused kernel applies (f32 on
/// the CPU), `composed(x)` elsewhere.
fn fused_or(
    x: &Tensor,
    op: impl CustomOp1 + Send + Sync + 'static,
    composed: impl FnOnce(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    if fused_ok(x) {
        x.contiguous()?.apply_op1(op)
    } else {
        composed(x)
    }
}

/// The contiguous f32 data of a CPU tensor's storage under `layout`.
pub(crate) fn f32_data<'a>(storage: &'a CpuStorage, layout: &Layout, what: &str) -> Result<&'a [f32]> {
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{what}: input must be contiguous")))?;
    Ok(&storage.as_slice::<f32>()?[start..end])
}

fn last_dim(layout: &Layout) -> Result<usize> {
    layout.shape().dims().last().copied().ok_or_else(|| candle_core::Error::Msg("rowwise op on a scalar".into()))
}

/// Sum of a row with eight independent accumulators (vectorises; the
/// sequential fold would not, since float addition is not associative).
#[inline]
fn sum8(xs: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = xs.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            acc[i] += c[i];
        }
    }
    acc.iter().sum::<f32>() + rest.iter().sum::<f32>()
}

/// Dot product of two rows, eight accumulators.
#[inline]
fn dot8(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let rest: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + rest
}

#[inline]
fn max8(xs: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 8];
    let chunks = xs.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            acc[i] = acc[i].max(c[i]);
        }
    }
    rest.iter().fold(acc.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)), |m, &v| m.max(v))
}

/// `exp` of every element, in place: Cephes' `expf` (range reduction by
/// `ln 2` in two parts, degree-6 polynomial, exponent built from bits) written
/// without branches so that the loop vectorises; libm's `expf` is a scalar call
/// per element and was 7 % of a denoising step. Relative error below 2.5e-7
/// on [-87.3, 88] (test); above 88 the result is exp(88) = 1.7e38 (softmax
/// and sigmoid only need it huge); below -87.3 it is exactly 0. libm would
/// give subnormals down to -103.9, and a masked attention score (bias -1e9)
/// must give 0, not the smallest normal: divided by the row sum that becomes
/// a subnormal, and every later multiply with it is ~100x slower on x86 (a
/// clamp-only version made training 7x slower on padded instructions).
fn exp_in_place(xs: &mut [f32]) {
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: x + ROUND - ROUND rounds to an integer
    const LOWEST: f32 = -87.336_55; // exp(LOWEST) = 1.18e-38, the smallest normal f32
    for v in xs.iter_mut() {
        let input = *v;
        let x = input.clamp(LOWEST, 88.0);
        let t = x * std::f32::consts::LOG2_E + ROUND;
        // t's low mantissa bits hold the rounded integer: a bit cast, where
        // `n as i32` (saturating, NaN-checked) would stop the loop vectorising.
        let n_bits = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
        let n = t - ROUND;
        let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
        let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
            + 1.666_666_5e-1)
            * r
            + 5.000_000_1e-1;
        let y = p * r * r + r + 1.0;
        let e = y * f32::from_bits(((n_bits + 127) as u32) << 23);
        *v = if input < LOWEST { 0.0 } else { e };
    }
}

// ---------------------------------------------------------------- softmax

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "worldfly-softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(storage, layout, self.name())?;
        let d = last_dim(layout)?;
        let mut y = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
            let m = max8(xr);
            for (o, &v) in yr.iter_mut().zip(xr) {
                *o = v - m;
            }
            exp_in_place(yr);
            let inv = 1.0 / sum8(yr);
            yr.iter_mut().for_each(|o| *o *= inv);
        }
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    /// `dx = y * (g - <g, y>)` per row.
    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(&grad_res.contiguous()?, &SoftmaxBackward)?))
    }
}

/// Arguments: (y, g). Not differentiable itself (first-order training only).
struct SoftmaxBackward;

impl CustomOp2 for SoftmaxBackward {
    fn name(&self) -> &'static str {
        "worldfly-softmax-last-dim-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = f32_data(s1, l1, self.name())?;
        let g = f32_data(s2, l2, self.name())?;
        let d = last_dim(l1)?;
        let mut dx = vec![0f32; y.len()];
        for ((yr, gr), dr) in y.chunks_exact(d).zip(g.chunks_exact(d)).zip(dx.chunks_exact_mut(d)) {
            let s = dot8(yr, gr);
            for ((o, &yv), &gv) in dr.iter_mut().zip(yr).zip(gr) {
                *o = yv * (gv - s);
            }
        }
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// Softmax over the last dim (differentiable).
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    fused_or(x, Softmax, softmax_composed)
}

/// The composed reference: the max is detached, since softmax is invariant
/// to a per-row shift and backpropagating through `max` only adds work.
pub fn softmax_composed(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

// ---------------------------------------------------------------- layer norm

/// Mean and `1 / sqrt(var + eps)` of a row (two passes over a row in L1).
#[inline]
fn row_stats(xr: &[f32], eps: f32) -> (f32, f32) {
    let n = xr.len() as f32;
    let mean = sum8(xr) / n;
    let mut acc = [0f32; 8];
    let chunks = xr.chunks_exact(8);
    let rest: f32 = chunks.remainder().iter().map(|v| (v - mean) * (v - mean)).sum();
    for c in chunks {
        for i in 0..8 {
            let t = c[i] - mean;
            acc[i] += t * t;
        }
    }
    let var = (acc.iter().sum::<f32>() + rest) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

struct LayerNorm {
    eps: f32,
}

impl CustomOp1 for LayerNorm {
    fn name(&self) -> &'static str {
        "worldfly-layer-norm-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(storage, layout, self.name())?;
        let d = last_dim(layout)?;
        let mut y = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
            let (mean, rstd) = row_stats(xr, self.eps);
            for (o, &v) in yr.iter_mut().zip(xr) {
                *o = (v - mean) * rstd;
            }
        }
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    /// `dx = rstd * (g - mean(g) - y * mean(g * y))` per row.
    fn bwd(&self, arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let op = LayerNormBackward { eps: self.eps };
        Ok(Some(arg.contiguous()?.apply_op3_no_bwd(res, &grad_res.contiguous()?, &op)?))
    }
}

/// Arguments: (x, y, g).
struct LayerNormBackward {
    eps: f32,
}

impl CustomOp3 for LayerNormBackward {
    fn name(&self) -> &'static str {
        "worldfly-layer-norm-last-dim-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(s1, l1, self.name())?;
        let y = f32_data(s2, l2, self.name())?;
        let g = f32_data(s3, l3, self.name())?;
        let d = last_dim(l1)?;
        let n = d as f32;
        let mut dx = vec![0f32; x.len()];
        let rows = x.chunks_exact(d).zip(y.chunks_exact(d)).zip(g.chunks_exact(d)).zip(dx.chunks_exact_mut(d));
        for (((xr, yr), gr), dr) in rows {
            let (_, rstd) = row_stats(xr, self.eps);
            let mean_g = sum8(gr) / n;
            let mean_gy = dot8(gr, yr) / n;
            for ((o, &yv), &gv) in dr.iter_mut().zip(yr).zip(gr) {
                *o = rstd * (gv - mean_g - yv * mean_gy);
            }
        }
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// Layer norm over the last dim without affine (differentiable).
pub fn layer_norm_last_dim(x: &Tensor, eps: f64) -> Result<Tensor> {
    fused_or(x, LayerNorm { eps: eps as f32 }, |x| layer_norm_composed(x, eps))
}

/// The composed reference.
pub fn layer_norm_composed(x: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred.broadcast_div(&(var + eps)?.sqrt()?)
}

// ---------------------------------------------------------------- GELU

/// `sigmoid(K (x + C x^3))` of every element of `x` into `out`.
fn gelu_gate(x: &[f32], out: &mut [f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = -GELU_K * (v + GELU_C * v * v * v);
    }
    exp_in_place(out);
    out.iter_mut().for_each(|o| *o = 1.0 / (1.0 + *o));
}

struct GeluTanh;

impl CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "worldfly-gelu-tanh"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(storage, layout, self.name())?;
        let mut y = vec![0f32; x.len()];
        gelu_gate(x, &mut y);
        y.iter_mut().zip(x).for_each(|(o, &v)| *o *= v);
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    /// With `s = sigmoid(z)`, `z = K (x + C x^3)`:
    /// `d/dx [x s] = s + x s (1 - s) K (1 + 3 C x^2)`.
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.contiguous()?.apply_op2_no_bwd(&grad_res.contiguous()?, &GeluTanhBackward)?))
    }
}

/// Arguments: (x, g).
struct GeluTanhBackward;

impl CustomOp2 for GeluTanhBackward {
    fn name(&self) -> &'static str {
        "worldfly-gelu-tanh-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(s1, l1, self.name())?;
        let g = f32_data(s2, l2, self.name())?;
        let mut dx = vec![0f32; x.len()];
        gelu_gate(x, &mut dx);
        for ((o, &v), &gv) in dx.iter_mut().zip(x).zip(g) {
            let s = *o;
            *o = gv * (s + v * s * (1.0 - s) * GELU_K * (1.0 + 3.0 * GELU_C * v * v));
        }
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// GELU, tanh approximation (DiT's and PyTorch's `GELU(approximate="tanh")`),
/// computed as `x * sigmoid(2 sqrt(2/pi) (x + 0.044715 x^3))`, the same
/// function since `(1 + tanh(z)) / 2 = sigmoid(2z)` (differentiable).
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    fused_or(x, GeluTanh, gelu_tanh_composed)
}

/// The composed reference (candle's `gelu` calls libm `tanhf` per element,
/// slower than `expf`; `sigmoid` has a backward pass).
pub fn gelu_tanh_composed(x: &Tensor) -> Result<Tensor> {
    let x3 = (x.sqr()? * x)?;
    let z = (x + x3.affine(GELU_C as f64, 0.0)?)?.affine(GELU_K as f64, 0.0)?;
    x * candle_nn::ops::sigmoid(&z)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    type Op = fn(&Tensor) -> Result<Tensor>;

    fn norm(x: &Tensor) -> Result<Tensor> {
        layer_norm_last_dim(x, 1e-6)
    }
    fn norm_ref(x: &Tensor) -> Result<Tensor> {
        layer_norm_composed(x, 1e-6)
    }

    /// Rows of width 13 (not a multiple of 8: the remainder paths) and 64.
    fn inputs() -> Vec<Tensor> {
        let dev = Device::Cpu;
        [13usize, 64]
            .iter()
            .enumerate()
            .map(|(i, &d)| {
                let n = 3 * d;
                let v: Vec<f32> = (0..n).map(|j| ((j * 7919 + i * 31) % 97) as f32 / 97.0 * 6.0 - 3.0).collect();
                Tensor::from_vec(v, (3, d), &dev).unwrap()
            })
            .collect()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    const PAIRS: [(&str, Op, Op); 3] = [
        ("softmax", softmax_last_dim, softmax_composed),
        ("layer norm", norm, norm_ref),
        ("gelu", gelu_tanh, gelu_tanh_composed),
    ];

    #[test]
    fn fused_forward_equals_composed() {
        for x in inputs() {
            for (name, fused, composed) in PAIRS {
                let d = max_diff(&fused(&x).unwrap(), &composed(&x).unwrap());
                assert!(d < 1e-5, "{name}: forward differs by {d}");
            }
        }
    }

    /// The backward pass against the composed ops' autograd, with a
    /// non-uniform upstream gradient (a weighted sum), so a wrong `bwd`
    /// (or a missing one) cannot pass.
    #[test]
    fn fused_backward_equals_composed_autograd() {
        for x in inputs() {
            let w = Tensor::arange(0f32, x.elem_count() as f32, x.device()).unwrap().reshape(x.shape()).unwrap();
            let w = (w.affine(0.37, 0.0).unwrap().sin().unwrap() + 0.5).unwrap();
            for (name, fused, composed) in PAIRS {
                let grad_of = |f: Op| {
                    let v = Var::from_tensor(&x).unwrap();
                    let loss = (f(v.as_tensor()).unwrap() * &w).unwrap().sum_all().unwrap();
                    loss.backward().unwrap().get(v.as_tensor()).expect("a gradient").clone()
                };
                let (gf, gc) = (grad_of(fused), grad_of(composed));
                let scale = gc.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
                let d = max_diff(&gf, &gc);
                assert!(scale > 1e-3, "{name}: the reference gradient is degenerate");
                assert!(d < 1e-4 * scale.max(1.0), "{name}: gradient differs by {d} (scale {scale})");
            }
        }
    }

    /// A central finite difference on one element: the composed autograd is
    /// itself checked, not only the agreement of the two.
    #[test]
    fn fused_backward_matches_finite_differences() {
        let x = &inputs()[0];
        let w = Tensor::arange(0f32, x.elem_count() as f32, x.device()).unwrap().reshape(x.shape()).unwrap().cos().unwrap();
        let flat: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        for (name, fused, _) in PAIRS {
            let v = Var::from_tensor(x).unwrap();
            let loss = (fused(v.as_tensor()).unwrap() * &w).unwrap().sum_all().unwrap();
            let g: Vec<f32> = loss.backward().unwrap().get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            for idx in [0usize, 5, 20] {
                let eval = |delta: f32| {
                    let mut p = flat.clone();
                    p[idx] += delta;
                    let t = Tensor::from_vec(p, x.shape(), x.device()).unwrap();
                    (fused(&t).unwrap().to_dtype(DType::F64).unwrap() * w.to_dtype(DType::F64).unwrap())
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f64>()
                        .unwrap()
                };
                let h = 1e-2f32;
                let fd = (eval(h) - eval(-h)) / (2.0 * h as f64);
                assert!((fd - g[idx] as f64).abs() < 2e-3 * fd.abs().max(1.0), "{name}[{idx}]: autograd {} vs finite difference {fd}", g[idx]);
            }
        }
    }

    #[test]
    fn vectorised_exp_is_within_a_few_ulp_of_exp() {
        let xs: Vec<f32> = (0..200_001).map(|i| -87.0 + 175.0 * i as f32 / 200_000.0).collect();
        let mut ys = xs.clone();
        exp_in_place(&mut ys);
        for (&x, &y) in xs.iter().zip(&ys) {
            let want = (x as f64).exp();
            let rel = ((y as f64 - want) / want).abs();
            assert!(rel < 2.5e-7, "exp({x}) = {y}, want {want} (relative error {rel:e})");
        }
        let mut limits = vec![-1e9f32, -88.0, f32::NEG_INFINITY, 1e4, f32::NAN];
        exp_in_place(&mut limits);
        assert_eq!(&limits[..3], &[0.0, 0.0, 0.0], "below the normal range exp must be exactly 0 (no subnormals)");
        assert!(limits[3] > 1e38 && limits[4].is_nan(), "{limits:?}");
    }

    /// A masked key (score bias -1e9) gets probability exactly 0 and no
    /// probability is subnormal (subnormals slow every later multiply).
    #[test]
    fn softmax_of_masked_scores_is_exactly_zero() {
        let x = Tensor::new(&[[0.5f32, -1e9, 1.0, -1e9, -80.0]], &Device::Cpu).unwrap();
        let p: Vec<f32> = softmax_last_dim(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!((p[1], p[3]), (0.0, 0.0), "{p:?}");
        assert!(p.iter().all(|v| *v == 0.0 || v.is_normal()), "subnormal probability in {p:?}");
    }

    #[test]
    fn strided_inputs_are_handled() {
        let x = inputs().remove(1).t().unwrap(); // [64, 3], non-contiguous
        for (name, fused, composed) in PAIRS {
            let d = max_diff(&fused(&x).unwrap(), &composed(&x).unwrap());
            assert!(d < 1e-5, "{name}: forward on a transposed input differs by {d}");
        }
    }
}
