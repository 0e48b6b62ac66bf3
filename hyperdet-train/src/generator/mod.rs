//! The generative enhancement stage (paper Sec. 3.4): `hyperdet train-gen` (EDM diffusion or
//! flow matching over the conditional UNet) and `hyperdet enhance` (the hyper cloud of every
//! keyframe into a keyed cache, the Table 3 metrics).

pub mod config;
pub mod data;
pub mod enhance;
pub mod train;

use anyhow::{Result, bail};
use std::path::PathBuf;
use std::time::Instant;

pub use config::GenConfig;
pub use enhance::{EnhanceOptions, EnhanceReport, enhance};
pub use train::{GenTrainOptions, GenTrainOutcome, train_gen};

#[derive(clap::Args)]
pub struct TrainGenArgs {
    /// Generator config (TOML; see `experiments/gen_*.toml`).
    pub config: PathBuf,
    /// Start from scratch even if the run directory has a checkpoint.
    #[arg(long)]
    pub restart: bool,
    /// Override `data.root`.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Override `out_dir`.
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    /// Stop after this many steps in all (a checkpoint is written; rerun to resume).
    #[arg(long)]
    pub stop_after: Option<usize>,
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

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

pub fn train_gen_main(a: &TrainGenArgs) -> Result<()> {
    let cfg = load(&a.config, &a.data, &a.out_dir)?;
    let t0 = Instant::now();
    let out = train_gen(
        &cfg,
        &GenTrainOptions {
            resume: !a.restart,
            stop_after_steps: a.stop_after,
            quiet: false,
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
pub struct EnhanceArgs {
    /// Generator config (the one it was trained with; sampling and recovery settings may differ).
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
}

pub fn enhance_main(a: &EnhanceArgs) -> Result<()> {
    let cfg = load(&a.config, &a.data, &a.out_dir)?;
    if !a.sweep_thresholds.is_empty() && !a.eval {
        bail!("--sweep-thresholds needs --eval (the sweep is scored, not written)");
    }
    let sweep = enhance::threshold_sweep(&cfg.recovery, &a.sweep_thresholds, a.sweep_filling);
    let t0 = Instant::now();
    let r = enhance(
        &cfg,
        &EnhanceOptions {
            split: a.split.clone(),
            out: a.out.clone(),
            checkpoint: a.checkpoint.clone(),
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
        s.push_str("| foreground | threshold | filling | CD | HD | F-score | generated pts |\n|---|---|---|---|---|---|---|\n");
        s.push_str(&format!(
            "| condition alone (P~) | - | - | {} | {} | {:.4} | - |\n",
            f(c.chamfer),
            f(c.hausdorff),
            c.f_score
        ));
        for row in &r.quality {
            let g = &row.summary.generated;
            s.push_str(&format!(
                "| generated (P^) | {} | {:?} | {} | {} | {:.4} | {:.0} |\n",
                row.recovery.threshold,
                row.recovery.filling,
                f(g.chamfer),
                f(g.hausdorff),
                g.f_score,
                row.generated_per_frame
            ));
        }
    }
    s
}
