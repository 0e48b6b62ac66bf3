//! Detector training, inference and benchmarks: `hyperdet train-det`, `hyperdet detect`,
//! `hyperdet bench det`.

pub mod config;
pub mod data;
pub mod train;

use crate::run::train_loop::RunArgs;
use anyhow::{Context, Result};
use burn::module::Module;
use hyperdet_data::Dataset;
use hyperdet_data::stats::median;
use std::path::PathBuf;
use std::time::Instant;

pub use crate::device::DeviceChoice;
pub use config::ExperimentConfig;
pub use train::{TrainOptions, TrainOutcome, detect_main, train};

#[derive(clap::Args)]
pub struct TrainDetArgs {
    /// Experiment config (TOML; see `experiments/`).
    pub config: PathBuf,
    /// Skip the evaluation at the end.
    #[arg(long)]
    pub no_eval: bool,
    #[command(flatten)]
    pub run: RunArgs,
}

pub fn train_det_main(args: &TrainDetArgs) -> Result<()> {
    let a = &args.run;
    let mut cfg = ExperimentConfig::load(&args.config)?;
    if let Some(d) = &a.data {
        cfg.data.root = d.clone();
    }
    if let Some(o) = &a.out_dir {
        cfg.out_dir = o.clone();
    }
    if a.device.is_some() {
        cfg.device = a.device;
    }
    let t0 = Instant::now();
    let out = train(
        &cfg,
        &TrainOptions {
            resume: !a.restart,
            stop_after_steps: a.stop_after,
            no_eval: args.no_eval,
            quiet: false,
        },
    )?;
    let median_ms = median(&out.step_ms);
    eprintln!(
        "{}: {} steps in all, {} this run in {:.1} s (median step {:.0} ms); run dir {}",
        cfg.name,
        out.steps,
        out.step_ms.len(),
        t0.elapsed().as_secs_f64(),
        median_ms,
        out.run_dir.display()
    );
    if let (Some(first), Some(last)) = (out.losses.first(), out.losses.last()) {
        eprintln!(
            "loss {:.4} (step {}) -> {:.4} (step {})",
            first.1, first.0, last.1, last.0
        );
    }
    if let Some(s) = &out.summary {
        print!("{}", s.render());
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct DetectArgs {
    #[arg(long)]
    pub config: PathBuf,
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset root (default: the config's `data.root`).
    #[arg(long)]
    pub data: Option<PathBuf>,
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Submission JSON to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Also evaluate the submission (the split must be annotated).
    #[arg(long)]
    pub eval: bool,
    /// Compute on this device (default: the config's `device`, else cpu).
    #[arg(long, value_enum)]
    pub device: Option<DeviceChoice>,
}

pub fn detect_cmd(a: &DetectArgs) -> Result<()> {
    let s = detect_main(
        &a.config,
        &a.checkpoint,
        a.data.as_deref(),
        &a.split,
        &a.out,
        a.eval,
        a.device,
    )?;
    eprintln!("wrote {}", a.out.display());
    if let Some(s) = s {
        print!("{}", s.render());
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct BenchDetArgs {
    /// Experiment config (its data, input and model).
    pub config: PathBuf,
    /// Override `data.root`.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Keyframes timed.
    #[arg(long, default_value_t = 8)]
    pub frames: usize,
    /// Repetitions per keyframe (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Time inference only (no training steps).
    #[arg(long)]
    pub no_train: bool,
    /// Compute on this device (default: the config's `device`, else cpu).
    #[arg(long, value_enum)]
    pub device: Option<DeviceChoice>,
}

/// Process CPU time in ms (all threads); NaN where the clock is unavailable.
fn cpu_ms() -> f64 {
    crate::run::cputime::process_cpu_seconds().map_or(f64::NAN, |s| s * 1e3)
}

/// Forward latency per keyframe (inference, batch 1) and training step time (batch of the
/// config), medians.
pub fn bench_det_main(a: &BenchDetArgs) -> Result<()> {
    let mut cfg = ExperimentConfig::load(&a.config)?;
    if let Some(d) = &a.data {
        cfg.data.root = d.clone();
    }
    let choice = cfg.device_choice(a.device);
    let plain = crate::device::open(choice)?;
    let ds = Dataset::open(&cfg.data.root)
        .with_context(|| format!("opening dataset {}", cfg.data.root.display()))?;
    let mut tokens = ds.split_keyframes(&cfg.data.val_split)?;
    if tokens.is_empty() {
        anyhow::bail!(
            "split {:?} of {} has no keyframes to time (data.val_split of {})",
            cfg.data.val_split,
            cfg.data.root.display(),
            a.config.display()
        );
    }
    tokens.truncate(a.frames.max(1));
    let model = train::init_model(&cfg, &plain)?;
    let classes = model.classes();
    let samples: Vec<_> = data::load_samples(&ds, &tokens, &cfg.data, &classes)?
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    let eval_model = model.valid();
    let mut voxelize_ms = Vec::new();
    let mut fwd_ms = Vec::new();
    let mut fwd_cpu_ms = Vec::new();
    let mut decode_ms = Vec::new();
    let mut points = Vec::new();
    let mut voxels_n = Vec::new();
    for s in &samples {
        let f = s.point_features();
        points.push(f.len() as f64);
        for _ in 0..a.reps.max(1) {
            let t0 = Instant::now();
            let v = eval_model.voxelize(&[&f])?;
            let t1 = Instant::now();
            if v.is_empty() {
                continue;
            }
            let c1 = cpu_ms();
            let o = eval_model.forward(&v, &plain)?;
            // force the lazy outputs
            let d = hyperdet_det::model::decode::decode(&eval_model.config, &o);
            let t2 = Instant::now();
            fwd_cpu_ms.push(cpu_ms() - c1);
            drop(d);
            voxelize_ms.push((t1 - t0).as_secs_f64() * 1e3);
            fwd_ms.push((t2 - t1).as_secs_f64() * 1e3);
            voxels_n.push(v.len() as f64);
        }
        let t = Instant::now();
        let v = eval_model.voxelize(&[&f])?;
        if !v.is_empty() {
            let o = eval_model.forward(&v, &plain)?;
            hyperdet_det::model::decode::decode(&eval_model.config, &o)?;
        }
        decode_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    // training steps
    let ad = plain.clone().autodiff();
    let mut tm = train::init_model(&cfg, &ad)?;
    let mut state = crate::run::optim::AdamState::default();
    let bs = cfg.train.batch_size;
    let mut step_ms = Vec::new();
    let mut step_cpu_ms = Vec::new();
    for rep in 0..if a.no_train { 0 } else { a.reps.max(1) + 1 } {
        for chunk in samples.chunks(bs) {
            let t0 = Instant::now();
            let c0 = cpu_ms();
            let (m, log) = train::train_step(tm, chunk, &mut state, &cfg, 1000, &ad)?;
            tm = m;
            if rep > 0 && log.is_some() {
                step_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                step_cpu_ms.push(cpu_ms() - c0);
            }
        }
    }
    println!(
        "{} ({:?}, {:?} input), {} keyframes x {} reps, device {}",
        cfg.name,
        cfg.model.arch,
        cfg.data.input,
        samples.len(),
        a.reps,
        crate::device::describe(choice, &plain)
    );
    println!(
        "  points per keyframe (median) {:.0}, voxels {:.0}",
        median(&points),
        median(&voxels_n)
    );
    println!(
        "  voxelize {:.2} ms, forward + decode {:.1} ms per keyframe (median; process CPU {:.1} ms)",
        median(&voxelize_ms),
        median(&fwd_ms),
        median(&fwd_cpu_ms)
    );
    println!(
        "  end to end (voxelize + forward + decode) {:.1} ms per keyframe (median)",
        median(&decode_ms)
    );
    if step_ms.is_empty() {
        println!("  training step: not timed (--no-train)");
    } else {
        println!(
            "  training step (batch {bs}, forward + loss + backward + optimiser) {:.0} ms (median; process CPU {:.0} ms)",
            median(&step_ms),
            median(&step_cpu_ms)
        );
    }
    Ok(())
}
