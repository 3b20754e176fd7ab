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
