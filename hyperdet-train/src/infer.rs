//! `hyperdet infer`: the deployed radar-only pipeline (paper Sec. 4.5), from raw radar sweeps
//! to boxes, keyframe by keyframe in time order, with per-stage latency.
//!
//! Stages per keyframe: read (the radar sweeps of the window ending at the keyframe, and the
//! ego motion: nothing later, no LiDAR), accumulate, validate, compensate (the refinement of
//! the generator's `data.refine`), views, generator (a one-step student or a trained model's
//! sampler), recovery, voxelize, detector, decode (+ NMS). Reading and refinement of keyframe
//! k + 1 run on a second thread while keyframe k is in the networks (a queue of one): that
//! raises the throughput on two cores (wall time per keyframe), not the latency of a keyframe.
//! The end-to-end latency of a keyframe is from its release to its boxes. By default a
//! keyframe is read as soon as the queue has room (as fast as the pipeline takes them), its
//! latency counted from the start of its read (so it includes its wait in the queue);
//! `--period-ms P` releases keyframe k at `k * P` after
//! the start, as a sensor delivering keyframes at that period would (TruckScenes' keyframes:
//! 500 ms), so that with a period longer than the processing the latency is a keyframe's own
//! time through the stages, without the next keyframe's work sharing the cores.

use anyhow::{Context, Result, bail};
use burn::module::Module;
use hyperdet_data::Dataset;
use hyperdet_data::cloud::HyperCloud;
use hyperdet_data::geometry::Pose;
use hyperdet_data::refine::refine;
use hyperdet_det::eval::{EvalBox, Meta, Submission};
use hyperdet_det::model::decode;
use hyperdet_det::sample::{DetSample, PointFeatures};
use hyperdet_gen::recovery::recover;
use hyperdet_gen::views::condition_batch;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

use crate::det::config::ExperimentConfig;
use crate::det::train::{MODEL_GROUP, init_model, to_eval_box};
use crate::generator::Generator;
use crate::run::checkpoint::Checkpoint;

#[derive(clap::Args)]
pub struct InferArgs {
    /// The detector's experiment config (its model and evaluation protocol).
    #[arg(long)]
    pub detector: PathBuf,
    /// The detector's checkpoint (required unless --untrained).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// A latency benchmark that needs no trained model: the detector and the generator's
    /// network start from their configs' seeded initial weights (their cost does not depend on
    /// the weights), and recovery reads the condition's own views in place of the untrained
    /// network's output, so that the generated points are as many as the condition's occupied
    /// cells rather than noise. The boxes mean nothing (--eval is refused).
    #[arg(long)]
    pub untrained: bool,
    /// The generator: a distillation config (its one-step student) or a train-gen config (its
    /// sampler). Without it the detector sees the refined cloud.
    #[arg(long)]
    pub generator: Option<PathBuf>,
    /// Dataset root (default: the detector config's `data.root`).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Override the generator runs' `out_dir`.
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    #[arg(long, default_value = "val")]
    pub split: String,
    /// At most this many keyframes (the first ones in time order).
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Release keyframe k at k * this many milliseconds after the start (a sensor's keyframe
    /// period; TruckScenes: 500); default: all at once.
    #[arg(long)]
    pub period_ms: Option<f64>,
    /// Submission JSON to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Also evaluate the submission (the split must be annotated).
    #[arg(long)]
    pub eval: bool,
    /// Print the latency report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Compute on this device (default: the detector config's `device`, else cpu).
    #[arg(long, value_enum)]
    pub device: Option<crate::device::DeviceChoice>,
}

/// The stages, in order.
pub const STAGES: [&str; 10] = [
    "read",
    "accumulate",
    "validate",
    "compensate",
    "views",
    "generator",
    "recovery",
    "voxelize",
    "detector",
    "decode",
];

/// Median and 95th percentile of one stage, ms.
#[derive(Debug, Clone, Serialize)]
pub struct StageLatency {
    pub stage: String,
    pub median_ms: f64,
    pub p95_ms: f64,
}

/// What `infer` measured.
#[derive(Debug, Clone, Serialize)]
pub struct InferReport {
    pub keyframes: usize,
    pub threads: usize,
    pub generator: Option<String>,
    pub nfe: Option<usize>,
    pub resolution: Option<usize>,
    pub stages: Vec<StageLatency>,
    /// Sum of the stage medians (the latency of one keyframe with nothing overlapped).
    pub sum_of_stages_ms: f64,
    /// From the start of a keyframe's read to its boxes (overlap included), median and p95.
    pub end_to_end_median_ms: f64,
    pub end_to_end_p95_ms: f64,
    /// The release period (`--period-ms`), if any.
    pub period_ms: Option<f64>,
    /// Wall time over keyframes (1000 / throughput).
    pub wall_ms_per_keyframe: f64,
    pub mean_points: f64,
    /// Initial weights (`--untrained`): the timings hold, the boxes mean nothing.
    pub untrained: bool,
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i]
}

/// A keyframe after the first thread: its refined cloud, pose and stage times.
struct Refined {
    token: String,
    cloud: HyperCloud,
    pose: Pose,
    start: Instant,
    ms: [f64; 4],
}

pub fn infer_main(a: &InferArgs) -> Result<()> {
    let (sub, report) = infer(a)?;
    sub.write(&a.out)?;
    eprintln!("wrote {}", a.out.display());
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", render(&report));
    }
    if a.eval {
        let det = ExperimentConfig::load(&a.detector)?;
        let root = a.data.clone().unwrap_or(det.data.root.clone());
        let ds = Dataset::open(&root)?;
        let s = crate::det::train::evaluate_protocol(&ds, &a.split, &sub, det.eval.protocol)?;
        print!("{}", s.render());
    }
    Ok(())
}

/// Runs the pipeline; the submission and the latency report.
pub fn infer(a: &InferArgs) -> Result<(Submission, InferReport)> {
    if a.untrained && a.eval {
        bail!("--untrained gives boxes of untrained weights: --eval would score nothing real");
    }
    if a.untrained && a.checkpoint.is_some() {
        bail!("--untrained starts from initial weights: drop --checkpoint (or --untrained)");
    }
    let period = match a.period_ms {
        Some(p) if !(p.is_finite() && p > 0.0 && p <= 3.6e6) => {
            bail!("--period-ms {p}: must be a positive number of milliseconds (at most an hour)")
        }
        p => p.map(|p| std::time::Duration::from_secs_f64(p / 1e3)),
    };
    let det = ExperimentConfig::load(&a.detector)?;
    let root = a.data.clone().unwrap_or(det.data.root.clone());
    let choice = det.device_choice(a.device);
    let device = crate::device::open(choice)?;
    // The generator is loaded as it was trained (its config's data), then pointed at the
    // dataset inferred on.
    let generator = match &a.generator {
        Some(g) => {
            let mut g = if a.untrained {
                Generator::untrained(g, &device)?
            } else {
                Generator::load(g, None, None, a.out_dir.as_deref(), &device)?
            };
            g.cfg.data.root = root.clone();
            Some(g)
        }
        None => None,
    };
    let rc = match &generator {
        Some(g) => {
            if g.cfg.data.refine != det.data.refine {
                bail!(
                    "the generator {} refines with other parameters than the detector {} (data.refine differs): the detector was trained on another input",
                    g.name,
                    det.name
                );
            }
            g.cfg.data.refine.clone()
        }
        None => crate::det::data::refine_config(&det.data),
    };
    let ds = Dataset::open(&root).with_context(|| format!("opening dataset {}", root.display()))?;
    let model = match (&a.checkpoint, a.untrained) {
        (_, true) => init_model(&det, &device)?.valid(),
        (Some(ck), false) => Checkpoint::read(ck)?
            .load_module(MODEL_GROUP, init_model(&det, &device)?)?
            .valid(),
        (None, false) => {
            bail!("--checkpoint is required (or --untrained for a latency benchmark)")
        }
    };
    // Said once the inputs are read, so that bad input is the one line of its error.
    eprintln!("device {}", crate::device::describe(choice, &device));
    let mut tokens: Vec<String> = ds
        .split_keyframes(&a.split)?
        .into_iter()
        .map(str::to_string)
        .collect();
    if let Some(n) = a.max_frames {
        tokens.truncate(n);
    }
    if tokens.is_empty() {
        bail!("split {:?} of {} has no keyframes", a.split, root.display());
    }
    // Radar only: the frame options never load the LiDAR.
    let opts = rc.frame_options(false);
    let n = tokens.len();
    let mut stage_ms: Vec<Vec<f64>> = vec![Vec::with_capacity(n); STAGES.len()];
    let mut e2e = Vec::with_capacity(n);
    let mut points = 0usize;
    let mut sub = Submission::new(Meta::radar_only());
    let t_all = Instant::now();
    std::thread::scope(|scope| -> Result<()> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Refined>>(1);
        let ds = &ds;
        let tokens = &tokens;
        let opts = &opts;
        let rc = &rc;
        scope.spawn(move || {
            for (k, tok) in tokens.iter().enumerate() {
                let start = match period {
                    Some(p) => {
                        let release = t_all + p * k as u32;
                        std::thread::sleep(release.saturating_duration_since(Instant::now()));
                        release
                    }
                    None => Instant::now(),
                };
                let began = Instant::now();
                let r = ds
                    .frame(tok, opts)
                    .with_context(|| format!("keyframe {tok}"))
                    .map(|frame| {
                        let read = began.elapsed().as_secs_f64() * 1e3;
                        let r = refine(&frame, rc);
                        Refined {
                            token: tok.clone(),
                            cloud: r.cloud,
                            pose: frame.global_from_ego,
                            start,
                            ms: [
                                read,
                                r.times.accumulate_ms,
                                r.times.validate_ms,
                                r.times.compensate_ms,
                            ],
                        }
                    });
                let failed = r.is_err();
                if tx.send(r).is_err() || failed {
                    return;
                }
            }
        });
        for _ in 0..n {
            let r = rx
                .recv()
                .map_err(|_| anyhow::anyhow!("the reading thread stopped"))??;
            for (i, v) in r.ms.iter().enumerate() {
                stage_ms[i].push(*v);
            }
            let mut t = Instant::now();
            let mut lap = |k: usize, t: &mut Instant| {
                let now = Instant::now();
                stage_ms[k].push((now - *t).as_secs_f64() * 1e3);
                *t = now;
            };
            let cloud = match &generator {
                Some(g) => {
                    let cond = condition_batch(&[&r.cloud], &g.cfg.views)?;
                    let stand_in = a.untrained.then(|| cond.data.clone());
                    lap(4, &mut t);
                    let (pred, _) = g.predict_from(cond, &[r.token.as_str()], &device)?;
                    lap(5, &mut t);
                    let views = stand_in.as_deref().unwrap_or(&pred);
                    let rec = recover(views, &r.cloud, &g.cfg.views, &g.cfg.recovery)?;
                    lap(6, &mut t);
                    rec.cloud
                }
                None => r.cloud,
            };
            points += cloud.len();
            let sample = DetSample {
                sample_token: r.token.clone(),
                cloud,
                boxes: Vec::new(),
            };
            let feats: Vec<PointFeatures> = sample.point_features();
            let voxels = model.voxelize(&[&feats])?;
            lap(7, &mut t);
            let boxes: Vec<EvalBox> = if voxels.is_empty() {
                lap(8, &mut t);
                lap(9, &mut t);
                Vec::new()
            } else {
                let o = model.forward(&voxels, &device)?;
                // The outputs are lazy until read: decode forces the network; the split
                // between the two is where the first tensor is read.
                lap(8, &mut t);
                let d = decode::decode(&model.config, &o)?;
                lap(9, &mut t);
                d.into_iter()
                    .next()
                    .unwrap_or_default()
                    .iter()
                    .map(|x| to_eval_box(&r.token, x, &r.pose))
                    .collect()
            };
            sub.results.add_boxes(&r.token, boxes);
            e2e.push(r.start.elapsed().as_secs_f64() * 1e3);
        }
        Ok(())
    })?;
    let wall = t_all.elapsed().as_secs_f64() * 1e3;
    let stages: Vec<StageLatency> = STAGES
        .iter()
        .zip(&stage_ms)
        .filter(|(_, v)| !v.is_empty())
        .map(|(s, v)| StageLatency {
            stage: s.to_string(),
            median_ms: quantile(v, 0.5),
            p95_ms: quantile(v, 0.95),
        })
        .collect();
    let report = InferReport {
        keyframes: n,
        threads: rayon::current_num_threads(),
        generator: generator
            .as_ref()
            .map(|g| format!("{} ({})", g.name, g.model())),
        nfe: generator.as_ref().map(Generator::nfe),
        resolution: generator.as_ref().map(|g| g.cfg.views.resolution),
        sum_of_stages_ms: stages.iter().map(|s| s.median_ms).sum(),
        stages,
        end_to_end_median_ms: quantile(&e2e, 0.5),
        end_to_end_p95_ms: quantile(&e2e, 0.95),
        period_ms: a.period_ms,
        wall_ms_per_keyframe: wall / n as f64,
        mean_points: points as f64 / n as f64,
        untrained: a.untrained,
    };
    Ok((sub, report))
}

/// The paper's deployed pipeline on an RTX 4090 (Sec. 4.5), ms.
pub const PAPER_MS: [(&str, f64); 4] = [
    ("refinement", 42.0),
    ("one-step student", 69.0),
    ("VoxelNeXt", 43.0),
    ("total", 154.0),
];

pub fn render(r: &InferReport) -> String {
    let mut s = format!(
        "{} keyframes, {} threads, generator {} (NFE {}, {} px), {:.0} points per keyframe\n| stage | median ms | p95 ms |\n|---|---|---|\n",
        r.keyframes,
        r.threads,
        r.generator.as_deref().unwrap_or("none (refined input)"),
        r.nfe.map_or("-".into(), |x| x.to_string()),
        r.resolution.map_or("-".into(), |x| x.to_string()),
        r.mean_points
    );
    if r.untrained {
        s.insert_str(
            0,
            "untrained weights (a latency benchmark: recovery reads the condition's own views; the boxes mean nothing)\n",
        );
    }
    s.insert_str(0, &format!("{}\n", crate::run::machine::cpu_model()));
    for st in &r.stages {
        s.push_str(&format!(
            "| {} | {:.1} | {:.1} |\n",
            st.stage, st.median_ms, st.p95_ms
        ));
    }
    s.push_str(&format!(
        "| sum of stage medians | {:.1} | |\n| end to end per keyframe ({}) | {:.1} | {:.1} |\n| wall per keyframe (1 / throughput) | {:.1} | |\n",
        r.sum_of_stages_ms,
        match r.period_ms {
            Some(p) => format!("released every {p} ms"),
            None => "as fast as possible, queued".to_string(),
        },
        r.end_to_end_median_ms,
        r.end_to_end_p95_ms,
        r.wall_ms_per_keyframe
    ));
    s.push_str("paper (RTX 4090):");
    for (k, v) in PAPER_MS {
        s.push_str(&format!(" {k} {v:.0} ms;"));
    }
    s.push('\n');
    s
}
