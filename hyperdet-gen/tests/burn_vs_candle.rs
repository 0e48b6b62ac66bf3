//! burn's dense kernels (flex backend) held against candle-core, an independent implementation:
//! conv2d (stride, padding, groups), matmul (batched), group normalisation, and the conv2d
//! gradients that training relies on (against candle's autograd).

use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};

fn rnd(n: usize, seed: u64) -> Vec<f32> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| r.random_range(-1.0f32..1.0)).collect()
}

fn burn4(v: &[f32], s: [usize; 4], d: &Device) -> Tensor<4> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), d)
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    let worst = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / (1.0 + y.abs()))
        .fold(0.0f32, f32::max);
    assert!(worst < tol, "{what}: worst relative difference {worst}");
}

#[test]
fn conv2d_matches_candle() {
    let dev = Device::flex();
    let cdev = candle_core::Device::Cpu;
    for (cin, cout, k, stride, pad, groups, hw) in [
        (3, 8, 3, 1, 1, 1, 17),
        (8, 16, 3, 2, 1, 1, 16),
        (8, 8, 1, 1, 0, 1, 9),
        (6, 12, 3, 1, 1, 3, 11),
        (4, 4, 5, 2, 2, 1, 13),
    ] {
        let x = rnd(2 * cin * hw * hw, 1);
        let w = rnd(cout * (cin / groups) * k * k, 2);
        let b = rnd(cout, 3);
        let out = burn::tensor::module::conv2d(
            burn4(&x, [2, cin, hw, hw], &dev),
            burn4(&w, [cout, cin / groups, k, k], &dev),
            Some(Tensor::from_data(TensorData::new(b.clone(), [cout]), &dev)),
            ConvOptions::new([stride, stride], [pad, pad], [1, 1], groups),
        );
        let cx = candle_core::Tensor::from_vec(x, (2, cin, hw, hw), &cdev).unwrap();
        let cw = candle_core::Tensor::from_vec(w, (cout, cin / groups, k, k), &cdev).unwrap();
        let cb = candle_core::Tensor::from_vec(b, (1, cout, 1, 1), &cdev).unwrap();
        let cref = cx
            .conv2d(&cw, pad, stride, 1, groups)
            .unwrap()
            .broadcast_add(&cb)
            .unwrap();
        assert_eq!(out.dims().to_vec(), cref.dims().to_vec());
        close(
            &to_vec(out),
            &cref.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            1e-4,
            "conv2d",
        );
    }
}

#[test]
fn batched_matmul_matches_candle() {
    let dev = Device::flex();
    let (b, m, k, n) = (3, 37, 64, 29);
    let a = rnd(b * m * k, 4);
    let c = rnd(b * k * n, 5);
    let out = Tensor::<3>::from_data(TensorData::new(a.clone(), [b, m, k]), &dev).matmul(
        Tensor::<3>::from_data(TensorData::new(c.clone(), [b, k, n]), &dev),
    );
    let cd = candle_core::Device::Cpu;
    let r = candle_core::Tensor::from_vec(a, (b, m, k), &cd)
        .unwrap()
        .matmul(&candle_core::Tensor::from_vec(c, (b, k, n), &cd).unwrap())
        .unwrap();
    close(
        &to_vec(out),
        &r.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        1e-4,
        "matmul",
    );
}

#[test]
fn group_norm_matches_candle() {
    let dev = Device::flex();
    let (n, c, h, w, g) = (2, 8, 5, 6, 4);
    let x = rnd(n * c * h * w, 6);
    let gn = burn::nn::GroupNormConfig::new(g, c).init(&dev);
    let out = gn.forward(burn4(&x, [n, c, h, w], &dev));
    // candle: normalise each (sample, group) over its channels and pixels, biased variance.
    let cd = candle_core::Device::Cpu;
    let t = candle_core::Tensor::from_vec(x, (n, g, (c / g) * h * w), &cd).unwrap();
    let mean = t.mean_keepdim(2).unwrap();
    let centred = t.broadcast_sub(&mean).unwrap();
    let var = centred.sqr().unwrap().mean_keepdim(2).unwrap();
    let r = centred
        .broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
        .unwrap();
    close(
        &to_vec(out),
        &r.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        1e-4,
        "group_norm",
    );
}

#[test]
fn conv2d_gradients_match_candle_autograd() {
    let dev = Device::flex().autodiff();
    let (cin, cout, k, hw) = (4, 6, 3, 10);
    let x = rnd(cin * hw * hw, 7);
    let w = rnd(cout * cin * k * k, 8);
    let bx = burn4(&x, [1, cin, hw, hw], &dev).require_grad();
    let bw = burn4(&w, [cout, cin, k, k], &dev).require_grad();
    let y = burn::tensor::module::conv2d(
        bx.clone(),
        bw.clone(),
        None,
        ConvOptions::new([2, 2], [1, 1], [1, 1], 1),
    );
    // loss = sum(y^2) / 2, so dL/dy = y.
    let grads = (y.clone() * y).sum().div_scalar(2.0).backward();
    let gx = to_vec(bx.grad(&grads).unwrap());
    let gw = to_vec(bw.grad(&grads).unwrap());
    let cd = candle_core::Device::Cpu;
    let cx = candle_core::Var::from_tensor(
        &candle_core::Tensor::from_vec(x, (1, cin, hw, hw), &cd).unwrap(),
    )
    .unwrap();
    let cw = candle_core::Var::from_tensor(
        &candle_core::Tensor::from_vec(w, (cout, cin, k, k), &cd).unwrap(),
    )
    .unwrap();
    let cy = cx.as_tensor().conv2d(cw.as_tensor(), 1, 2, 1, 1).unwrap();
    let loss = (cy.sqr().unwrap().sum_all().unwrap() / 2.0).unwrap();
    let cg = loss.backward().unwrap();
    close(
        &gx,
        &cg.get(cx.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        1e-3,
        "d/dx",
    );
    close(
        &gw,
        &cg.get(cw.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        1e-3,
        "d/dw",
    );
}
