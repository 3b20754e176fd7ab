//! candle's backward pass as this project patches it
//! (`third_party/candle-core`: the first gradient of a node is stored, later
//! ones added). These graphs exercise both branches of the accumulation (a
//! node with one consumer, a node with several) and the subtracting rules
//! (`Sub`'s right-hand side, `Div`'s, `Neg`), against derivatives worked out
//! by hand.

use candle_core::{Device, Tensor, Var};

fn vals() -> Vec<f32> {
    vec![-1.5, -0.25, 0.5, 1.0, 2.0, 3.5]
}

fn grad(f: impl Fn(&Tensor) -> Tensor) -> Vec<f32> {
    let x = Var::from_vec(vals(), 6, &Device::Cpu).unwrap();
    let loss = f(x.as_tensor()).sum_all().unwrap();
    let g = loss.backward().unwrap();
    g.get(x.as_tensor()).expect("x has a gradient").to_vec1().unwrap()
}

fn assert_close(got: &[f32], want: impl Fn(f32) -> f32, what: &str) {
    for (x, g) in vals().into_iter().zip(got) {
        let w = want(x);
        assert!((g - w).abs() < 1e-5 * w.abs().max(1.0), "{what} at x = {x}: autograd {g}, by hand {w}");
    }
}

#[test]
fn fan_in_accumulates_every_consumer() {
    // x feeds four consumers: d/dx (x*x + 3x - x) = 2x + 2
    let g = grad(|x| ((x * x).unwrap() + (x * 3.0).unwrap() - x).unwrap());
    assert_close(&g, |x| 2.0 * x + 2.0, "x*x + 3x - x");
}

#[test]
fn subtracting_rules_negate_the_first_gradient() {
    // Sub's right-hand side alone: d/dx (1 - x) = -1
    let one = Tensor::ones(6, candle_core::DType::F32, &Device::Cpu).unwrap();
    let g = grad(|x| (&one - x).unwrap());
    assert_close(&g, |_| -1.0, "1 - x");
    // Neg alone: d/dx (-x) = -1
    let g = grad(|x| x.neg().unwrap());
    assert_close(&g, |_| -1.0, "-x");
    // Div, x in both places: d/dx x / (x^2 + 1) = (1 - x^2) / (x^2 + 1)^2
    let g = grad(|x| x.div(&(x.sqr().unwrap() + 1.0).unwrap()).unwrap());
    assert_close(&g, |x| (1.0 - x * x) / (x * x + 1.0).powi(2), "x / (x^2 + 1)");
}

#[test]
fn broadcasts_and_reductions_accumulate_into_their_source() {
    // y = x - mean(x), loss = sum(y * w): d/dx_i = w_i - mean(w)
    let w = Tensor::new(&[1f32, -2.0, 0.5, 3.0, 0.0, 1.5], &Device::Cpu).unwrap();
    let g = grad(|x| {
        let x2 = x.unsqueeze(0).unwrap();
        let y = x2.broadcast_sub(&x2.mean_keepdim(1).unwrap()).unwrap();
        (y.squeeze(0).unwrap() * &w).unwrap()
    });
    let wv: Vec<f32> = w.to_vec1().unwrap();
    let mean = wv.iter().sum::<f32>() / 6.0;
    for (i, gi) in g.iter().enumerate() {
        assert!((gi - (wv[i] - mean)).abs() < 1e-5, "element {i}: {gi} vs {}", wv[i] - mean);
    }
}

/// Sums over leading and middle dims (the patched contiguous-run path of
/// `third_party/candle-core`'s reduce) equal a plain loop that adds the terms
/// in source order, bit for bit; the all-strided path (`[0, 2]`) too.
#[test]
fn sums_over_non_trailing_dims_match_a_plain_loop() {
    let (a, b, c) = (3usize, 4usize, 5usize);
    let v: Vec<f32> = (0..a * b * c).map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.173).collect();
    let x = Tensor::from_vec(v.clone(), (a, b, c), &Device::Cpu).unwrap();
    for dims in [vec![0usize], vec![1], vec![0, 1], vec![0, 2]] {
        let got: Vec<f32> = x.sum_keepdim(dims.clone()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let keep = |d: usize, i: usize| if dims.contains(&d) { 0 } else { i };
        let out_dims = [a, b, c].iter().enumerate().map(|(d, &n)| if dims.contains(&d) { 1 } else { n }).collect::<Vec<_>>();
        let mut want = vec![0f32; out_dims.iter().product()];
        for i in 0..a {
            for j in 0..b {
                for k in 0..c {
                    let o = (keep(0, i) * out_dims[1] + keep(1, j)) * out_dims[2] + keep(2, k);
                    want[o] += v[(i * b + j) * c + k];
                }
            }
        }
        assert_eq!(got, want, "sum over {dims:?}");
    }
}
