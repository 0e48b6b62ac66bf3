//! The generative enhancement stage (paper Sec. 3.4): `hyperdet train-gen` (EDM diffusion or
//! flow matching over the conditional UNet) and `hyperdet enhance` (the hyper cloud of every
//! keyframe into a keyed cache, the Table 3 metrics).

pub mod config;
pub mod data;
pub mod distill;
pub mod enhance;
pub mod train;

use crate::device::DeviceChoice;
use crate::run::train_loop::RunArgs;
use anyhow::{Result, bail};
use hyperdet_data::stats::median;
use hyperdet_gen::quality::MeanMetrics;
use hyperdet_gen::recovery::RecoveryConfig;
use std::path::PathBuf;
use std::time::Instant;

pub use config::GenConfig;
pub use distill::{Distill, DistillConfig, DistillOptions, DistillOutcome, distill};
pub use enhance::{EnhanceOptions, EnhanceReport, Generator, enhance};
pub use train::{GenTrainOptions, GenTrainOutcome, train_gen};

#[derive(clap::Args)]
pub struct TrainGenArgs {
    /// Generator config (TOML; see `experiments/gen_*.toml`).
    pub config: PathBuf,
    #[command(flatten)]
    pub run: RunArgs,
}

fn load(
    config: &std::path::Path,
    data: &Option<PathBuf>,
    out_dir: &Option<PathBuf>,
) -> Result<GenConfig> {
    let mut cfg = GenConfig::load(config)?;
    if let Some(d) = data {
        cfg.data.root = d.clone();
    }
    if let Some(o) = out_dir {
        cfg.out_dir = o.clone();
    }
    Ok(cfg)
}

pub fn train_gen_main(args: &TrainGenArgs) -> Result<()> {
    let a = &args.run;
    let cfg = load(&args.config, &a.data, &a.out_dir)?;
    let t0 = Instant::now();
    let out = train_gen(
        &cfg,
        &GenTrainOptions {
            resume: !a.restart,
            stop_after_steps: a.stop_after,
            quiet: false,
            device: a.device,
        },
    )?;
    eprintln!(
        "{} ({}, {} px): {} steps in all, {} this run in {:.1} s (median step {:.0} ms); checkpoint {}",
        cfg.name,
        cfg.formulation.name(),
        cfg.views.resolution,
        out.steps,
        out.step_ms.len(),
        t0.elapsed().as_secs_f64(),
        median(&out.step_ms),
        out.checkpoint.display()
    );
    if out.losses.len() >= 2 {
        // Mean of the first and last tenth: single losses are noisy (random sigmas / times).
        let k = (out.losses.len() / 10).max(1);
        let mean = |s: &[(usize, f64)]| s.iter().map(|x| x.1).sum::<f64>() / s.len() as f64;
        eprintln!(
            "loss {:.4} (mean of steps {}..{}) -> {:.4} (mean of steps {}..{})",
            mean(&out.losses[..k]),
            out.losses[0].0,
            out.losses[k - 1].0,
            mean(&out.losses[out.losses.len() - k..]),
            out.losses[out.losses.len() - k].0,
            out.losses[out.losses.len() - 1].0
        );
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct DistillArgs {
    /// Distillation config (TOML; names its EDM teacher's config; see `experiments/distill_*.toml`).
    pub config: PathBuf,
    #[command(flatten)]
    pub run: RunArgs,
}

pub fn distill_main(args: &DistillArgs) -> Result<()> {
    let a = &args.run;
    let d = Distill::load(&args.config, a.data.as_deref(), a.out_dir.as_deref())?;
    let t0 = Instant::now();
    let out = distill(
        &d,
        &DistillOptions {
            resume: !a.restart,
            stop_after_steps: a.stop_after,
            quiet: false,
            device: a.device,
        },
    )?;
    eprintln!(
        "{} (student of {}): {} steps in all, {} this run in {:.1} s (median step {:.0} ms); checkpoint {}",
        d.cfg.name,
        d.teacher.name,
        out.steps,
        out.step_ms.len(),
        t0.elapsed().as_secs_f64(),
        median(&out.step_ms),
        d.checkpoint().display()
    );
    if out.losses.len() >= 2 {
        let k = (out.losses.len() / 10).max(1);
        let mean = |s: &[(usize, f64)]| s.iter().map(|x| x.1).sum::<f64>() / s.len() as f64;
        eprintln!(
            "consistency loss {:.5} (mean of the first {k} steps) -> {:.5} (mean of the last {k})",
            mean(&out.losses[..k]),
            mean(&out.losses[out.losses.len() - k..])
        );
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct EnhanceArgs {
    /// Generator config (the one it was trained with; sampling and recovery settings may
    /// differ), or a distillation config (its one-step student samples).
    pub config: PathBuf,
    /// Split to enhance.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Cache directory to write the hyper clouds into.
    #[arg(long)]
    pub out: PathBuf,
    /// Generator checkpoint (default: `<out_dir>/<name>/checkpoint.hdck`).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Override `data.root`.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Override `out_dir`.
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    /// At most this many keyframes of the split.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Also score the generated foreground against the pseudo-radar targets (Table 3; reads
    /// the LiDAR).
    #[arg(long)]
    pub eval: bool,
    /// With --eval: also score these recovery thresholds on the same samples (comma list).
    #[arg(long, value_delimiter = ',')]
    pub sweep_thresholds: Vec<f32>,
    /// With --sweep-thresholds: each threshold also with filling (z-run).
    #[arg(long)]
    pub sweep_filling: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Sample on this device (default: the config's `device`, else cpu).
    #[arg(long, value_enum)]
    pub device: Option<DeviceChoice>,
}

pub fn enhance_main(a: &EnhanceArgs) -> Result<()> {
    if !a.sweep_thresholds.is_empty() && !a.eval {
        bail!("--sweep-thresholds needs --eval (the sweep is scored, not written)");
    }
    let choice = DeviceChoice::resolve(a.device, crate::device::config_device(&a.config)?);
    let device = crate::device::open(choice)?;
    let g = Generator::load(
        &a.config,
        a.checkpoint.as_deref(),
        a.data.as_deref(),
        a.out_dir.as_deref(),
        &device,
    )?;
    // Said once the config and checkpoint are read, so that bad input is one line.
    eprintln!("device {}", crate::device::describe(choice, &device));
    let sweep = enhance::threshold_sweep(&g.cfg.recovery, &a.sweep_thresholds, a.sweep_filling);
    let t0 = Instant::now();
    let r = enhance(
        &g,
        &EnhanceOptions {
            split: a.split.clone(),
            out: a.out.clone(),
            max_frames: a.max_frames,
            evaluate: a.eval,
            sweep,
            quiet: false,
        },
    )?;
    eprintln!(
        "{} keyframes of {} ({} sampled) in {:.1} s into {}",
        r.keyframes,
        r.split,
        r.sampled,
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", render(&r));
    }
    Ok(())
}

/// The report as text: timing, point counts and the Table 3 rows.
pub fn render(r: &EnhanceReport) -> String {
    let mut s = String::new();
    let ms = |v: Option<f64>| v.map_or("-".into(), |x| format!("{x:.0}"));
    s.push_str(&format!(
        "{} ({}, {} px, NFE {}): sampling {} ms, recovery {} ms per keyframe (median); {:.0} measured + {:.0} generated points per keyframe\n",
        r.name,
        r.formulation,
        r.resolution,
        r.nfe,
        ms(r.sample_ms_per_frame),
        ms(r.recovery_ms_per_frame),
        r.mean_measured,
        r.mean_generated
    ));
    if let Some(first) = r.quality.first() {
        let c = &first.summary.condition;
        let f = |x: Option<f64>| x.map_or("-".into(), |v| format!("{v:.4}"));
        s.push_str(&format!(
            "Table 3 metrics ({} keyframes with target foreground, tau {} m)\n",
            first.summary.frames, c.tau
        ));
        s.push_str("| scored | threshold | filling | skip explained | CD | CD-L2 | HD | F@0.25 | F@0.5 | F@1.0 | generated pts |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
        let line = |what: &str, rc: Option<&RecoveryConfig>, m: &MeanMetrics, pts: Option<f64>| {
            let (t, fill, skip) = rc.map_or(("-".into(), "-".into(), "-".into()), |rc| {
                (
                    rc.threshold.to_string(),
                    format!("{:?}", rc.filling),
                    rc.skip_explained.to_string(),
                )
            });
            format!(
                "| {what} | {t} | {fill} | {skip} | {} | {} | {} | {:.4} | {:.4} | {:.4} | {} |\n",
                f(m.chamfer),
                f(m.chamfer_l2),
                f(m.hausdorff),
                m.f_at[0],
                m.f_at[1],
                m.f_at[2],
                pts.map_or("-".into(), |p| format!("{p:.0}"))
            )
        };
        s.push_str(&line("condition alone (P~)", None, c, None));
        for row in &r.quality {
            let rc = Some(&row.recovery);
            let pts = Some(row.generated_per_frame);
            if let Some(o) = &row.oracle {
                let pts = Some(o.generated_per_frame);
                s.push_str(&line("oracle P~ + F^", rc, &o.summary.generated, pts));
                s.push_str(&line("oracle F^ alone", rc, &o.summary.generated_only, pts));
            }
            s.push_str(&line("generated P~ + F^", rc, &row.summary.generated, pts));
            s.push_str(&line(
                "generated F^ alone",
                rc,
                &row.summary.generated_only,
                pts,
            ));
        }
    }
    s
}

#[derive(clap::Args)]
pub struct BenchGenArgs {
    /// Generator config (its views, network and formulation; no dataset is read).
    pub config: PathBuf,
    /// Repetitions of each measurement (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Keyframes per measurement (3 images each); default: `train.batch_size`.
    #[arg(long)]
    pub batch: Option<usize>,
    /// Skip the training step.
    #[arg(long)]
    pub no_train: bool,
    /// Skip the full sampler (one denoiser evaluation is still timed).
    #[arg(long)]
    pub no_sample: bool,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// Measure on this device (default: the config's `device`, else cpu).
    #[arg(long, value_enum)]
    pub device: Option<DeviceChoice>,
}

/// What `hyperdet bench gen` measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GenBench {
    pub name: String,
    pub resolution: usize,
    pub keyframes: usize,
    pub threads: usize,
    pub params: u64,
    /// Analytic GFLOPs of one network evaluation per image (norms included) and per keyframe
    /// sample (three views x NFE).
    pub gflops_per_eval: f64,
    pub gflops_per_keyframe_sample: f64,
    pub nfe: usize,
    /// Median ms of one denoiser evaluation of the batch (3 x keyframes images).
    pub eval_ms: f64,
    /// Median ms of one training step (loss, backward, Adam, EMA) of the batch.
    pub train_step_ms: Option<f64>,
    /// The loss of the last training step timed (the step fails where it is not finite).
    pub train_loss: Option<f64>,
    /// Median ms per keyframe of the full sampler.
    pub sample_ms_per_keyframe: Option<f64>,
    /// A one-step student of this network per keyframe (one evaluation of the batch / k),
    /// and the ratio of the full sampler to it (same run).
    pub one_step_ms_per_keyframe: f64,
    pub sampler_over_one_step: Option<f64>,
    /// Peak resident memory of the process (VmHWM), MiB.
    pub peak_rss_mib: Option<f64>,
    /// The device allocator's pools after the measurements (`None` on the CPU backend, which
    /// reports none): the sum over pools of the most pages each held at once (an upper bound
    /// on the peak held together, which the training step sets), and the bytes reserved at the
    /// end, MiB.
    pub device_pool_peak_mib: Option<f64>,
    pub device_reserved_mib: Option<f64>,
}

/// The device pools' peak (sum over pools of the most pages held at once x page size) and the
/// bytes reserved now, MiB; `None` where the backend reports no pools.
pub fn device_pool_mib(device: &burn::tensor::Device) -> (Option<f64>, Option<f64>) {
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    let peak = device.memory_pool_report().map(|pools| {
        mib(pools
            .iter()
            .map(|p| p.pages_peak.saturating_mul(p.page_size))
            .sum())
    });
    let reserved = device.memory_pool_usage().map(|u| mib(u.bytes_reserved));
    (peak, reserved)
}

/// The process's peak resident set (Linux `VmHWM`), MiB.
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Times the generator of a config on random {-1, 1} views of its resolution.
pub fn bench_gen_main(a: &BenchGenArgs) -> Result<()> {
    use burn::module::Module;
    use burn::optim::GradientsParams;
    use burn::tensor::{Device, Tensor, TensorData};
    use rand::{Rng, SeedableRng};
    let cfg = GenConfig::load(&a.config)?;
    let k = a.batch.unwrap_or(cfg.train.batch_size).max(1);
    let r = cfg.views.resolution;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let n = 3 * k * r * r;
    let mut occ = |p: f64| -> Vec<f32> {
        (0..n)
            .map(|_| if rng.random_bool(p) { 1.0 } else { -1.0 })
            .collect()
    };
    let (x0v, cv) = (occ(0.02), occ(0.01));
    let views = train::view_indices(k);
    let unet = cfg.net.unet();
    let cost = hyperdet_gen::flops::unet_cost(&unet, r, true)?;
    let formulation = cfg.formulation();
    let choice = DeviceChoice::resolve(a.device, cfg.device);
    let plain = crate::device::open(choice)?;
    eprintln!("device {}", crate::device::describe(choice, &plain));
    let net = train::init_net(&cfg, &plain)?.valid();
    let tensor = |v: &[f32], d: &Device| {
        Tensor::<4>::from_data(TensorData::new(v.to_vec(), [3 * k, 1, r, r]), d)
    };
    let reps = a.reps.max(1);
    let time = |f: &mut dyn FnMut() -> Result<()>| -> Result<f64> {
        f()?; // warm-up
        let mut ms = Vec::new();
        for _ in 0..reps {
            let t = Instant::now();
            f()?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        Ok(median(&ms))
    };
    let edm = cfg.edm.edm();
    let eval_ms = time(&mut || {
        let out = edm.denoise(
            &net,
            tensor(&x0v, &plain),
            &vec![1.0; 3 * k],
            tensor(&cv, &plain),
            &views,
        )?;
        let _ = out.into_data();
        Ok(())
    })?;
    let mut train_loss = None;
    let train_step_ms = if a.no_train {
        None
    } else {
        let ad = plain.clone().autodiff();
        let mut model = train::init_net(&cfg, &ad)?;
        let mut ema = model.valid();
        let mut state = crate::run::optim::AdamState::default();
        let opt = cfg.train.optimizer();
        let mut step_rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let last = &mut train_loss;
        Some(time(&mut || {
            let l = formulation.loss(
                &model,
                tensor(&x0v, &ad),
                tensor(&cv, &ad),
                &views,
                &mut step_rng,
            )?;
            let value = l
                .clone()
                .into_data()
                .convert::<f64>()
                .try_to_vec::<f64>()
                .map_err(|e| anyhow::anyhow!("reading the loss: {e:?}"))?[0];
            if !value.is_finite() {
                anyhow::bail!("training step: the loss is {value}");
            }
            *last = Some(value);
            let grads = GradientsParams::from_grads(l.backward(), &model);
            let (m, ..) = crate::run::optim::step(model.clone(), grads, &mut state, &opt, 1000);
            model = m;
            ema = crate::run::ema::update(ema.clone(), &model, 0.999)?;
            Ok(())
        })?)
    };
    let sample_ms_per_keyframe = if a.no_sample {
        None
    } else {
        let noise = {
            let mut g = rand_chacha::ChaCha8Rng::seed_from_u64(2);
            (0..n)
                .map(|_| hyperdet_gen::noise::standard_normal(&mut g) as f32)
                .collect::<Vec<f32>>()
        };
        Some(
            time(&mut || {
                let z = vec![tensor(&noise, &plain)];
                let s = formulation.sample_from(&net, tensor(&cv, &plain), &views, z)?;
                let _ = s.x.into_data();
                Ok(())
            })? / k as f64,
        )
    };
    let (device_pool_peak_mib, device_reserved_mib) = device_pool_mib(&plain);
    let b = GenBench {
        name: cfg.name.clone(),
        resolution: r,
        keyframes: k,
        threads: rayon::current_num_threads(),
        params: cost.params,
        gflops_per_eval: cost.gflops(),
        gflops_per_keyframe_sample: formulation.gflops(&unet, r, 3)?,
        nfe: cfg.nfe(),
        eval_ms,
        train_step_ms,
        train_loss,
        sample_ms_per_keyframe,
        one_step_ms_per_keyframe: eval_ms / k as f64,
        sampler_over_one_step: sample_ms_per_keyframe.map(|s| s / (eval_ms / k as f64)),
        peak_rss_mib: peak_rss_mib(),
        device_pool_peak_mib,
        device_reserved_mib,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&b)?);
    } else {
        let o = |v: Option<f64>| v.map_or("-".into(), |x| format!("{x:.0}"));
        println!(
            "{} ({} px, {} keyframes = {} images, {} threads): {:.2} M params, {:.2} GFLOPs per evaluation per image",
            b.name,
            r,
            k,
            3 * k,
            b.threads,
            b.params as f64 / 1e6,
            b.gflops_per_eval
        );
        println!(
            "  one denoiser evaluation {:.0} ms; training step {} ms (loss {}); sampling (NFE {}) {} ms per keyframe ({:.1} GFLOPs); peak RSS {} MiB",
            b.eval_ms,
            o(b.train_step_ms),
            b.train_loss.map_or("-".into(), |l| format!("{l:.4}")),
            b.nfe,
            o(b.sample_ms_per_keyframe),
            b.gflops_per_keyframe_sample,
            o(b.peak_rss_mib)
        );
        if b.device_pool_peak_mib.is_some() || b.device_reserved_mib.is_some() {
            println!(
                "  device memory: pool peak {} MiB, reserved at the end {} MiB",
                o(b.device_pool_peak_mib),
                o(b.device_reserved_mib)
            );
        }
        println!(
            "  one-step student {:.0} ms per keyframe ({:.1} GFLOPs); sampler / one step = {}",
            b.one_step_ms_per_keyframe,
            b.gflops_per_eval * 3.0,
            b.sampler_over_one_step
                .map_or("-".into(), |r| format!("{r:.1}x"))
        );
    }
    Ok(())
}
