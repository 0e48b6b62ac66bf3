//! The conditional UNet: shapes, zero output at initialisation, errors on bad input, gradient
//! flow to every parameter, view conditioning (embedding and per-view nets), the sinusoidal
//! embedding in closed form, and the analytic FLOP count against a hand count and the
//! parameter count of the built module. An `#[ignore]`d test runs one EDM training step of the
//! paper-scale net at 512 px (run by hand: `cargo test --release -p hyperdet-gen --test network
//! -- --ignored paper_scale`).

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use hyperdet_gen::edm::EdmConfig;
use hyperdet_gen::flops::{NORM_FLOPS_PER_ELEMENT, unet_cost};
use hyperdet_gen::noise;
use hyperdet_gen::unet::{ConditionalNet, NetError, UNet, UNetConfig, timestep_embedding};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn vec4(t: Tensor<4>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn tiny() -> UNetConfig {
    UNetConfig::new()
        .with_base_channels(8)
        .with_channel_mult(vec![1, 2])
        .with_res_blocks(1)
        .with_attention_levels(vec![1])
        .with_groups(4)
}

fn inputs(b: usize, r: usize, seed: u64, d: &Device) -> (Tensor<4>, Tensor<4>, Tensor<1>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x = noise::normal([b, 1, r, r], &mut rng, d);
    let c = noise::normal([b, 1, r, r], &mut rng, d).sign();
    let n = noise::normal([b], &mut rng, d);
    (x, c, n)
}

fn randomise_output(mut net: UNet, d: &Device) -> UNet {
    let shape = net.out_conv.weight.dims();
    net.out_conv.weight =
        Param::from_tensor(Tensor::random(shape, Distribution::Normal(0.0, 0.5), d));
    net
}

/// Every float parameter drawn afresh from N(0, 0.3^2): the zero-initialised convs of the
/// ResBlocks would otherwise hide the embedding's scale-shift from the output.
struct RandomiseAll<'a>(&'a Device);

impl ModuleMapper for RandomiseAll<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, t, mapper) = param.consume();
        let r = Tensor::random(t.dims(), Distribution::Normal(0.0, 0.3), self.0);
        Param::from_mapped_value(id, r, mapper)
    }
}

#[test]
fn smoke_net_shape_and_zero_output_at_init() {
    let d = Device::flex();
    let net = UNetConfig::cpu_smoke().init(&d).unwrap();
    let (x, c, n) = inputs(3, 32, 1, &d);
    let y = net.forward_net(x, c, n, &[0, 1, 2]).unwrap();
    assert_eq!(y.dims(), [3, 1, 32, 32]);
    assert!(
        vec4(y).iter().all(|&v| v == 0.0),
        "zero-initialised output conv"
    );
}

#[test]
fn bad_inputs_and_configs_are_errors() {
    let d = Device::flex();
    let net = tiny().init(&d).unwrap();
    let (x, c, n) = inputs(2, 16, 2, &d);
    // Odd resolution for a two-level net.
    let (x9, c9, _) = inputs(2, 9, 2, &d);
    assert!(matches!(
        net.forward_net(x9, c9, n.clone(), &[0, 1]),
        Err(NetError::Shape(_))
    ));
    assert_eq!(
        net.forward_net(x.clone(), c.clone(), n.clone(), &[0, 3])
            .err(),
        Some(NetError::View(3))
    );
    assert!(
        net.forward_net(x.clone(), c.clone(), n.clone(), &[0])
            .is_err()
    );
    let (_, c8, _) = inputs(2, 8, 2, &d);
    assert!(net.forward_net(x, c8, n, &[0, 1]).is_err());
    for bad in [
        tiny().with_groups(3),
        tiny().with_channel_mult(vec![]),
        tiny().with_attention_levels(vec![2]),
        tiny().with_base_channels(7),
        tiny().with_dropout(1.0),
        tiny().with_res_blocks(0),
    ] {
        let e = bad.init(&d).unwrap_err();
        assert!(matches!(e, NetError::Config(_)), "{e}");
    }
    assert!(
        tiny()
            .with_groups(3)
            .validate()
            .unwrap_err()
            .to_string()
            .contains("groups")
    );
}

#[test]
fn sinusoidal_embedding_closed_form() {
    let d = Device::flex();
    let t = Tensor::<1>::from_data(TensorData::new(vec![0.0f32, 1.5, -0.7], [3]), &d);
    let e = timestep_embedding(t, 8)
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    for (row, tv) in [0.0f64, 1.5, -0.7].iter().enumerate() {
        for i in 0..4 {
            let f = (-(10000f64.ln()) * i as f64 / 4.0).exp();
            let (c, s) = (e[row * 8 + i], e[row * 8 + 4 + i]);
            assert!((f64::from(c) - (tv * f).cos()).abs() < 1e-6);
            assert!((f64::from(s) - (tv * f).sin()).abs() < 1e-6);
        }
    }
}

#[test]
fn views_condition_the_output() {
    let d = Device::flex();
    // Shared net: the view embedding changes the output of a non-zero net.
    let net = tiny().init(&d).unwrap().map(&mut RandomiseAll(&d));
    let (x, c, n) = inputs(1, 16, 3, &d);
    let a = vec4(
        net.forward_net(x.clone(), c.clone(), n.clone(), &[0])
            .unwrap(),
    );
    let b = vec4(
        net.forward_net(x.clone(), c.clone(), n.clone(), &[2])
            .unwrap(),
    );
    assert!(a.iter().zip(&b).any(|(p, q)| (p - q).abs() > 1e-4));
    // Per-view nets: a mixed batch gives each row its own net's output.
    let cfg = tiny().with_per_view_networks(true);
    let mut nets = cfg.init_views(&d).unwrap();
    assert_eq!(nets.nets.len(), 3);
    assert!(nets.nets.iter().all(|n| n.view_emb.is_none()));
    nets.nets = nets
        .nets
        .into_iter()
        .map(|n| randomise_output(n, &d))
        .collect();
    let (x, c, n) = inputs(4, 16, 4, &d);
    let views = [2, 0, 1, 0];
    let all = vec4(
        nets.forward_net(x.clone(), c.clone(), n.clone(), &views)
            .unwrap(),
    );
    let per = 16 * 16;
    for (row, &v) in views.iter().enumerate() {
        let idx = Tensor::<1, burn::tensor::Int>::from_data(
            TensorData::new(vec![row as i64], [1]),
            (&d, burn::tensor::DType::I64),
        );
        let one = nets.nets[v]
            .forward_net(
                x.clone().select(0, idx.clone()),
                c.clone().select(0, idx.clone()),
                n.clone().select(0, idx),
                &[v],
            )
            .unwrap();
        let one = vec4(one);
        let got = &all[row * per..(row + 1) * per];
        let err = one
            .iter()
            .zip(got)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f32::max);
        assert!(err < 1e-5, "row {row}: {err}");
    }
    // The shared-net config builds one network.
    assert_eq!(tiny().init_views(&d).unwrap().nets.len(), 1);
}

struct MissingGrads<'a> {
    grads: &'a GradientsParams,
    total: usize,
    missing: Vec<(ParamId, Vec<usize>)>,
}

impl ModuleVisitor for MissingGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.total += 1;
        let ok = self
            .grads
            .get::<D>(param.id)
            .is_some_and(|g| g.abs().sum().into_data().try_to_vec::<f32>().unwrap()[0] > 0.0);
        if !ok {
            self.missing.push((param.id, param.dims().to_vec()));
        }
    }
}

/// Every float parameter tracked (a fresh tensor is not).
struct Track;

impl ModuleMapper for Track {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, t, mapper) = param.consume();
        Param::from_mapped_value(id, t.require_grad(), mapper)
    }
}

struct Grads<'a> {
    grads: &'a GradientsParams,
    out: Vec<(Vec<usize>, Vec<f32>)>,
}

impl ModuleVisitor for Grads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let g = self
            .grads
            .get::<D>(param.id)
            .expect("every parameter has a gradient");
        self.out.push((
            g.dims().to_vec(),
            g.into_data().try_to_vec::<f32>().unwrap(),
        ));
    }
}

/// The UNet on the host kernels (the fused GroupNorm-convolution operations, the dense
/// convolution) against the same network on burn's generic layers
/// (`hyperdet_kernels::isa::generic`): the EDM loss at fixed sigmas and noise, and the gradient
/// of every parameter (each within 1e-3 of its largest magnitude), on a tiny net with every
/// parameter drawn afresh (so that no zero-initialised conv hides a gradient).
#[test]
fn host_kernels_match_burns_generic_layers_on_a_tiny_net() {
    let ad = Device::flex().autodiff();
    let net = tiny()
        .init(&ad)
        .unwrap()
        .map(&mut RandomiseAll(&ad))
        .map(&mut Track);
    let edm = EdmConfig::new();
    let (x0, c, _) = inputs(3, 16, 9, &ad);
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    let unit = noise::normal([3, 1, 16, 16], &mut rng, &ad);
    let run = || {
        let loss = edm
            .loss_at(
                &net,
                x0.clone().sign(),
                c.clone(),
                &[0, 1, 2],
                &[0.3, 1.0, 4.0],
                unit.clone(),
            )
            .unwrap();
        let value = loss.clone().into_data().try_to_vec::<f32>().unwrap()[0];
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        let mut v = Grads {
            grads: &grads,
            out: Vec::new(),
        };
        net.visit(&mut v);
        (value, v.out)
    };
    let (l_host, g_host) = run();
    let (l_generic, g_generic) = hyperdet_kernels::isa::generic(run);
    assert!(
        (l_host - l_generic).abs() <= 1e-5 * l_generic.abs().max(1.0),
        "loss {l_host} vs {l_generic}"
    );
    assert_eq!(g_host.len(), g_generic.len());
    assert!(g_host.len() > 40, "{} parameters", g_host.len());
    for (i, ((sa, a), (sb, b))) in g_host.iter().zip(&g_generic).enumerate() {
        assert_eq!(sa, sb, "parameter {i}: shapes");
        let scale = b.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        for (k, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-3 * scale,
                "parameter {i} {sa:?} [{k}]: host {x} vs generic {y} (scale {scale})"
            );
        }
    }
}

#[test]
fn gradient_reaches_every_parameter() {
    // The zero-initialised convs block the gradient of everything before them at step 0; after
    // two Adam steps (the output conv, then the ResBlocks' and attention's last convs, have moved)
    // every parameter must have a non-zero gradient.
    let ad = Device::flex().autodiff();
    let mut net = tiny().init(&ad).unwrap();
    let edm = EdmConfig::new();
    let mut opt = AdamConfig::new().init();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (x0, c, _) = inputs(3, 16, 6, &ad);
    let x0 = x0.sign();
    for step in 0..3 {
        let loss = edm
            .loss(&net, x0.clone(), c.clone(), &[0, 1, 2], &mut rng)
            .unwrap();
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        if step == 2 {
            let mut v = MissingGrads {
                grads: &grads,
                total: 0,
                missing: vec![],
            };
            net.visit(&mut v);
            assert!(v.total > 40, "{} parameters", v.total);
            assert!(v.missing.is_empty(), "no gradient: {:?}", v.missing);
        }
        net = opt.step(1e-3, net, grads);
    }
}

#[test]
fn flops_of_a_tiny_net_by_hand() {
    // base 4, mult (1, 2), 1 ResBlock per level, attention at level 1 and in the middle,
    // 2 groups, 8 px input; embedding width 16.
    let cfg = UNetConfig::new()
        .with_base_channels(4)
        .with_channel_mult(vec![1, 2])
        .with_res_blocks(1)
        .with_attention_levels(vec![1])
        .with_head_channels(64)
        .with_groups(2);
    let conv = |cin: u64, cout: u64, k: u64, r: u64| 2 * cin * k * k * cout * r * r;
    let lin = |n: u64, m: u64| 2 * n * m;
    // ResBlock(cin -> cout) at r px: 3x3 conv, emb linear 16 -> 2 cout, 3x3 conv, 1x1 skip.
    let res = |cin: u64, cout: u64, r: u64| {
        conv(cin, cout, 3, r)
            + lin(16, 2 * cout)
            + conv(cout, cout, 3, r)
            + if cin != cout {
                conv(cin, cout, 1, r)
            } else {
                0
            }
    };
    // Attention at c channels, r px: qkv 1x1, Q^T K and V A^T (2 T^2 c each), proj 1x1.
    let attn_conv = |c: u64, r: u64| conv(c, 3 * c, 1, r) + conv(c, c, 1, r);
    let attn_mm = |c: u64, r: u64| 4 * (r * r) * (r * r) * c;
    let want_conv_lin = lin(4, 16) + lin(16, 16)   // time embedding
        + conv(2, 4, 3, 8)                           // conv_in           -> skip 4 @ 8
        + res(4, 4, 8)                               // level 0 block     -> skip 4 @ 8
        + conv(4, 4, 3, 4)                           // downsample to 4 px -> skip 4 @ 4
        + res(4, 8, 4) + attn_conv(8, 4)             // level 1 block     -> skip 8 @ 4
        + res(8, 8, 4) + attn_conv(8, 4) + res(8, 8, 4) // middle
        + res(8 + 8, 8, 4) + attn_conv(8, 4)         // up level 1, skip 8
        + res(8 + 4, 8, 4) + attn_conv(8, 4)         // up level 1, skip 4 (the downsample's)
        + conv(8, 8, 3, 8)                           // upsample conv at 8 px
        + res(8 + 4, 4, 8)                           // up level 0, skip 4
        + res(4 + 4, 4, 8)                           // up level 0, skip 4 (conv_in's)
        + conv(4, 1, 3, 8); // output conv
    let want_attn = 4 * attn_mm(8, 4);
    let c = unet_cost(&cfg, 8, false).unwrap();
    assert_eq!(c.attention, want_attn);
    assert_eq!(c.conv + c.linear, want_conv_lin);
    assert_eq!(c.norm, 0);
    // Norms: every ResBlock has two (on its input and output channels), every attention one, plus
    // the output norm.
    let elems = |ch: u64, r: u64| ch * r * r;
    let norm_elems = elems(4, 8) + elems(4, 8)             // level 0 block
        + elems(4, 4) + elems(8, 4) + elems(8, 4)          // level 1 block + attention
        + 3 * elems(8, 4) + 2 * elems(8, 4)                // middle: res, attn, res
        + elems(16, 4) + elems(8, 4) + elems(8, 4)         // up 1a + attention
        + elems(12, 4) + elems(8, 4) + elems(8, 4)         // up 1b + attention
        + elems(12, 8) + elems(4, 8)                       // up 0a
        + elems(8, 8) + elems(4, 8)                        // up 0b
        + elems(4, 8); // output norm
    let with = unet_cost(&cfg, 8, true).unwrap();
    assert_eq!(with.norm, NORM_FLOPS_PER_ELEMENT * norm_elems);
    assert_eq!(with.flops(), c.flops() + with.norm);
    // The walk's parameter count is the built module's.
    let d = Device::flex();
    assert_eq!(c.params as usize, cfg.init(&d).unwrap().num_params());
    // Two levels: the resolution must be even.
    assert!(unet_cost(&cfg, 7, false).is_err());
}

#[test]
fn flops_walk_matches_the_smoke_and_paper_nets() {
    let d = Device::flex();
    for cfg in [
        UNetConfig::cpu_smoke(),
        UNetConfig::paper(),
        tiny().with_view_embedding(false),
    ] {
        let c = unet_cost(&cfg, 64, false).unwrap();
        assert_eq!(
            c.params as usize,
            cfg.init(&d).unwrap().num_params(),
            "{cfg:?}"
        );
    }
}

#[test]
#[ignore = "paper scale: minutes and several GB on CPU; run by hand"]
fn paper_scale_edm_training_step_at_512px() {
    let ad = Device::flex().autodiff();
    let cfg = UNetConfig::paper();
    let t0 = std::time::Instant::now();
    let net = cfg.init(&ad).unwrap();
    let init = t0.elapsed();
    let edm = EdmConfig::new();
    let mut opt = AdamConfig::new().init();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let x0 = noise::normal([1, 1, 512, 512], &mut rng, &ad).sign();
    let c = noise::normal([1, 1, 512, 512], &mut rng, &ad).sign();
    let t1 = std::time::Instant::now();
    let loss = edm.loss(&net, x0, c, &[0], &mut rng).unwrap();
    let fwd = t1.elapsed();
    let grads = GradientsParams::from_grads(loss.clone().backward(), &net);
    let bwd = t1.elapsed() - fwd;
    let _net = opt.step(1e-4, net, grads);
    let all = t1.elapsed();
    let l = loss.into_data().try_to_vec::<f32>().unwrap()[0];
    assert!(l.is_finite());
    let cost = unet_cost(&cfg, 512, false).unwrap();
    eprintln!(
        "paper-scale UNet: {} params, {:.1} GFLOPs/eval; init {:.1} s, forward+loss {:.1} s, \
         backward {:.1} s, step total {:.1} s, loss {l}",
        cost.params,
        cost.gflops(),
        init.as_secs_f64(),
        fwd.as_secs_f64(),
        bwd.as_secs_f64(),
        all.as_secs_f64()
    );
}
