//! The fast conv ops agree with candle's built-in ones: forward and every gradient.

use candle_core::{Device, Tensor, Var};
use ifactor_cip::nn::conv::{conv2d, conv_transpose2d};
use rand::{Rng, SeedableRng};

fn random(shape: &[usize], rng: &mut impl Rng) -> Tensor {
    let n = shape.iter().product::<usize>();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn assert_close(what: &str, ours: &Tensor, theirs: &Tensor) {
    assert_eq!(ours.dims(), theirs.dims(), "{what}: shapes");
    let a = ours.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = theirs.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let scale = b.iter().map(|v| v.abs()).fold(0f32, f32::max).max(1e-6);
    let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs() / scale).fold(0f32, f32::max);
    assert!(worst <= 1e-4, "{what}: max relative error {worst}");
}

/// Forward outputs agree, and so do the gradients of sum(y * probe) for every variable.
fn compare(what: &str, vars: &[&Var], ours: &Tensor, theirs: &Tensor, rng: &mut impl Rng) {
    assert_close(&format!("{what} forward"), ours, theirs);
    let probe = random(ours.dims(), rng);
    let g_ours = (ours * &probe).unwrap().sum_all().unwrap().backward().unwrap();
    let g_theirs = (theirs * &probe).unwrap().sum_all().unwrap().backward().unwrap();
    for (i, v) in vars.iter().enumerate() {
        assert_close(&format!("{what} gradient {i}"), g_ours.get(v).unwrap(), g_theirs.get(v).unwrap());
    }
}

/// (batch, c_in, h, w, c_out, k, stride, pad)
type Case = (usize, usize, usize, usize, usize, usize, usize, usize);

const CASES: &[Case] = &[
    (1, 3, 64, 64, 32, 4, 2, 0),
    (4, 32, 31, 31, 64, 4, 2, 0),
    (3, 5, 9, 7, 6, 3, 1, 1),
    (2, 4, 11, 11, 3, 3, 3, 2),
    (5, 2, 6, 6, 4, 2, 1, 0),
];

#[test]
fn conv2d_matches_candle_forward_and_gradients() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for &(b, ci, h, w, co, k, s, p) in CASES {
        let x = Var::from_tensor(&random(&[b, ci, h, w], &mut rng)).unwrap();
        let wt = Var::from_tensor(&random(&[co, ci, k, k], &mut rng)).unwrap();
        let what = format!("conv2d {b}x{ci}x{h}x{w} k{k} s{s} p{p}");
        compare(&what, &[&x, &wt], &conv2d(&x, &wt, s, p).unwrap(), &x.conv2d(&wt, p, s, 1, 1).unwrap(), &mut rng);
    }
}

#[test]
fn conv_transpose2d_matches_candle_forward_and_gradients() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    // (batch, c_in, h, w, c_out, k, stride): the decoder's layers and odd shapes, no padding.
    let cases = [
        (2, 64, 1, 1, 32, 5, 2),
        (1, 16, 5, 5, 8, 5, 2),
        (3, 8, 13, 13, 4, 6, 2),
        (2, 3, 4, 6, 5, 3, 1),
        (4, 2, 3, 3, 3, 2, 3),
    ];
    for (b, ci, h, w, co, k, s) in cases {
        let x = Var::from_tensor(&random(&[b, ci, h, w], &mut rng)).unwrap();
        let wt = Var::from_tensor(&random(&[ci, co, k, k], &mut rng)).unwrap();
        let what = format!("conv_transpose2d {b}x{ci}x{h}x{w} k{k} s{s}");
        compare(
            &what,
            &[&x, &wt],
            &conv_transpose2d(&x, &wt, s, 0).unwrap(),
            &x.conv_transpose2d(&wt, 0, 0, s, 1).unwrap(),
            &mut rng,
        );
    }
}

#[test]
fn conv_transpose2d_with_padding_matches_candle_forward_and_finite_differences() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let (x, wt) = (random(&[2, 3, 5, 4], &mut rng), random(&[3, 2, 4, 4], &mut rng));
    let ours = conv_transpose2d(&x, &wt, 2, 1).unwrap();
    assert_close("padded forward", &ours, &x.conv_transpose2d(&wt, 1, 0, 2, 1).unwrap());
    // Gradients against central differences of sum(y * probe), in f64 via a tiny step.
    let probe = random(ours.dims(), &mut rng);
    let xv = Var::from_tensor(&x).unwrap();
    let wv = Var::from_tensor(&wt).unwrap();
    let loss = |x: &Tensor, w: &Tensor| -> f32 {
        (conv_transpose2d(x, w, 2, 1).unwrap() * &probe).unwrap().sum_all().unwrap().to_scalar().unwrap()
    };
    let grads = (conv_transpose2d(&xv, &wv, 2, 1).unwrap() * &probe).unwrap().sum_all().unwrap().backward().unwrap();
    for (var, base, is_x) in [(&xv, &x, true), (&wv, &wt, false)] {
        let g = grads.get(var).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let flat = base.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for i in (0..flat.len()).step_by(7) {
            let bump = |d: f32| {
                let mut v = flat.clone();
                v[i] += d;
                let t = Tensor::from_vec(v, base.dims(), &Device::Cpu).unwrap();
                if is_x {
                    loss(&t, &wt)
                } else {
                    loss(&x, &t)
                }
            };
            let fd = (bump(1e-2) - bump(-1e-2)) / 2e-2;
            assert!(
                (fd - g[i]).abs() <= 1e-2 * (1.0 + fd.abs()),
                "element {i}: finite difference {fd}, gradient {}",
                g[i]
            );
        }
    }
}

#[test]
fn input_gradient_is_skipped_for_raw_pixels() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let pixels = random(&[2, 3, 16, 16], &mut rng);
    let wt = Var::from_tensor(&random(&[8, 3, 4, 4], &mut rng)).unwrap();
    let grads = conv2d(&pixels, &wt, 2, 0).unwrap().sum_all().unwrap().backward().unwrap();
    assert!(grads.get(&pixels).is_none());
    assert!(grads.get(&wt).is_some());
}

#[test]
fn fused_bias_and_relu_match_candle_composite() {
    use ifactor_cip::nn::conv::{conv_layer, ConvBackend, ConvSpec};
    use ifactor_cip::nn::Act;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    // (transpose, batch, c_in, side, c_out, k, stride, pad)
    for (transpose, b, ci, side, co, k, s, p) in
        [(false, 3, 4, 9, 5, 3, 2, 1), (true, 2, 6, 4, 3, 5, 2, 0), (false, 1, 2, 7, 4, 2, 1, 0)]
    {
        let x = Var::from_tensor(&random(&[b, ci, side, side], &mut rng)).unwrap();
        let w_shape = if transpose { [ci, co, k, k] } else { [co, ci, k, k] };
        let w = Var::from_tensor(&random(&w_shape, &mut rng)).unwrap();
        let bias = Var::from_tensor(&random(&[co], &mut rng)).unwrap();
        let spec = |backend| ConvSpec { stride: s, pad: p, transpose, act: Some(Act::Relu), backend };
        let what = format!("fused transpose={transpose} k{k} s{s} p{p}");
        let ours = conv_layer(&x, &w, Some(&bias), spec(ConvBackend::Fast)).unwrap();
        compare(
            &what,
            &[&x, &w, &bias],
            &ours,
            &conv_layer(&x, &w, Some(&bias), spec(ConvBackend::Candle)).unwrap(),
            &mut rng,
        );
    }
}

#[test]
fn the_gathered_ops_off_the_cpu_path_match_the_fast_ones_forward_and_gradients() {
    use ifactor_cip::nn::conv::{conv_layer, ConvBackend, ConvSpec};
    use ifactor_cip::nn::Act;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    // (transpose, batch, c_in, side, c_out, k, stride, pad): the encoder's and decoder's
    // layers, and padded and odd ones.
    for (transpose, b, ci, side, co, k, s, p) in [
        (false, 2, 3, 64, 8, 4, 2, 0),
        (false, 3, 8, 14, 16, 4, 2, 0),
        (false, 3, 5, 9, 6, 3, 1, 1),
        (true, 2, 16, 1, 8, 5, 2, 0),
        (true, 2, 8, 13, 3, 6, 2, 0),
        (true, 2, 3, 5, 2, 4, 2, 1),
    ] {
        let x = Var::from_tensor(&random(&[b, ci, side, side], &mut rng)).unwrap();
        let w_shape = if transpose { [ci, co, k, k] } else { [co, ci, k, k] };
        let w = Var::from_tensor(&random(&w_shape, &mut rng)).unwrap();
        let bias = Var::from_tensor(&random(&[co], &mut rng)).unwrap();
        let spec = |backend| ConvSpec { stride: s, pad: p, transpose, act: Some(Act::Relu), backend };
        compare(
            &format!("gathered transpose={transpose} {b}x{ci}x{side} k{k} s{s} p{p}"),
            &[&x, &w, &bias],
            &conv_layer(&x, &w, Some(&bias), spec(ConvBackend::Gather)).unwrap(),
            &conv_layer(&x, &w, Some(&bias), spec(ConvBackend::Fast)).unwrap(),
            &mut rng,
        );
    }
}
