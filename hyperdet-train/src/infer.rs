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
use burn::tensor::Device;
use hyperdet_data::Dataset;
use hyperdet_data::FrameOptions;
use hyperdet_data::cloud::HyperCloud;
use hyperdet_data::geometry::Pose;
use hyperdet_data::refine::RefineConfig;
use hyperdet_data::refine::refine;
use hyperdet_data::stats::median;
use hyperdet_det::eval::{EvalBox, Meta, Submission};
use hyperdet_det::model::DetectorNet;
use hyperdet_det::model::decode;
use hyperdet_det::sample::{DetSample, PointFeatures};
use hyperdet_gen::recovery::recover;
use hyperdet_gen::views::condition_batch;
use serde::Serialize;
use std::path::{Path, PathBuf};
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

/// The stages of a keyframe, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Read,
    Accumulate,
    Validate,
    Compensate,
    Views,
    Generator,
    Recovery,
    Voxelize,
    Detector,
    Decode,
}

impl Stage {
    /// Every stage, in order.
    pub const ALL: [Stage; 10] = [
        Stage::Read,
        Stage::Accumulate,
        Stage::Validate,
        Stage::Compensate,
        Stage::Views,
        Stage::Generator,
        Stage::Recovery,
        Stage::Voxelize,
        Stage::Detector,
        Stage::Decode,
    ];

    /// The name in the report.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Read => "read",
            Stage::Accumulate => "accumulate",
            Stage::Validate => "validate",
            Stage::Compensate => "compensate",
            Stage::Views => "views",
            Stage::Generator => "generator",
            Stage::Recovery => "recovery",
            Stage::Voxelize => "voxelize",
            Stage::Detector => "detector",
            Stage::Decode => "decode",
        }
    }
}

/// Each stage's times, ms, one per keyframe that went through it.
struct StageTimes([Vec<f64>; 10]);

impl StageTimes {
    fn new() -> Self {
        StageTimes(std::array::from_fn(|_| Vec::new()))
    }

    fn push(&mut self, stage: Stage, ms: f64) {
        self.0[stage as usize].push(ms);
    }

    /// Median and p95 of the stages that ran.
    fn latencies(&self) -> Vec<StageLatency> {
        Stage::ALL
            .iter()
            .zip(&self.0)
            .filter(|(_, v)| !v.is_empty())
            .map(|(s, v)| StageLatency {
                stage: s.name().to_string(),
                median_ms: median(v),
                p95_ms: quantile(v, 0.95),
            })
            .collect()
    }
}

/// A stopwatch that books the time since its last lap to a stage.
struct Laps<'a> {
    times: &'a mut StageTimes,
    t: Instant,
}

impl Laps<'_> {
    fn lap(&mut self, stage: Stage) {
        let now = Instant::now();
        self.times.push(stage, (now - self.t).as_secs_f64() * 1e3);
        self.t = now;
    }
}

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
    let period = check_args(a)?;
    let det = ExperimentConfig::load(&a.detector)?;
    let root = a.data.clone().unwrap_or(det.data.root.clone());
    let choice = det.device_choice(a.device);
    let device = crate::device::open(choice)?;
    let generator = load_generator(a, &root, &device)?;
    let rc = refine_config(generator.as_ref(), &det)?;
    let ds = Dataset::open(&root).with_context(|| format!("opening dataset {}", root.display()))?;
    let model = load_detector(a, &det, &device)?;
    // Said once the inputs are read, so that bad input is the one line of its error.
    eprintln!("device {}", crate::device::describe(choice, &device));
    let tokens = keyframes(a, &ds, &root)?;
    // Radar only: the frame options never load the LiDAR.
    let opts = rc.frame_options(false);
    let n = tokens.len();
    let mut times = StageTimes::new();
    let mut e2e = Vec::with_capacity(n);
    let mut points = 0usize;
    let mut sub = Submission::new(Meta::radar_only());
    let t_all = Instant::now();
    std::thread::scope(|scope| -> Result<()> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Refined>>(1);
        let (ds, tokens, opts, rc) = (&ds, &tokens, &opts, &rc);
        scope.spawn(move || read_and_refine(ds, tokens, opts, rc, period, t_all, &tx));
        for _ in 0..n {
            let r = rx
                .recv()
                .map_err(|_| anyhow::anyhow!("the reading thread stopped"))??;
            for (stage, v) in Stage::ALL.iter().zip(r.ms) {
                times.push(*stage, v);
            }
            let mut laps = Laps {
                times: &mut times,
                t: Instant::now(),
            };
            let cloud = match &generator {
                Some(g) => enhance(a, g, &r, &device, &mut laps)?,
                None => r.cloud,
            };
            points += cloud.len();
            let boxes = detect(&model, cloud, &r.token, &r.pose, &device, &mut laps)?;
            sub.results.add_boxes(&r.token, boxes);
            e2e.push(r.start.elapsed().as_secs_f64() * 1e3);
        }
        Ok(())
    })?;
    let wall = t_all.elapsed().as_secs_f64() * 1e3;
    let stages = times.latencies();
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
        end_to_end_median_ms: median(&e2e),
        end_to_end_p95_ms: quantile(&e2e, 0.95),
        period_ms: a.period_ms,
        wall_ms_per_keyframe: wall / n as f64,
        mean_points: points as f64 / n as f64,
        untrained: a.untrained,
    };
    Ok((sub, report))
}

/// The flags that exclude each other refused; the release period.
fn check_args(a: &InferArgs) -> Result<Option<std::time::Duration>> {
    if a.untrained && a.eval {
        bail!("--untrained gives boxes of untrained weights: --eval would score nothing real");
    }
    if a.untrained && a.checkpoint.is_some() {
        bail!("--untrained starts from initial weights: drop --checkpoint (or --untrained)");
    }
    Ok(match a.period_ms {
        Some(p) if !(p.is_finite() && p > 0.0 && p <= 3.6e6) => {
            bail!("--period-ms {p}: must be a positive number of milliseconds (at most an hour)")
        }
        p => p.map(|p| std::time::Duration::from_secs_f64(p / 1e3)),
    })
}

/// The generator, loaded as it was trained (its config's data), then pointed at the dataset
/// inferred on.
fn load_generator(a: &InferArgs, root: &Path, device: &Device) -> Result<Option<Generator>> {
    let Some(g) = &a.generator else {
        return Ok(None);
    };
    let mut g = if a.untrained {
        Generator::untrained(g, device)?
    } else {
        Generator::load(g, None, None, a.out_dir.as_deref(), device)?
    };
    g.cfg.data.root = root.to_path_buf();
    Ok(Some(g))
}

/// The refinement: the generator's, which must be the detector's.
fn refine_config(generator: Option<&Generator>, det: &ExperimentConfig) -> Result<RefineConfig> {
    Ok(match generator {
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
    })
}

/// The detector: its checkpoint's weights, or the config's initial ones (`--untrained`).
fn load_detector(a: &InferArgs, det: &ExperimentConfig, device: &Device) -> Result<DetectorNet> {
    Ok(match (&a.checkpoint, a.untrained) {
        (_, true) => init_model(det, device)?.valid(),
        (Some(ck), false) => Checkpoint::read(ck)?
            .load_module(MODEL_GROUP, init_model(det, device)?)?
            .valid(),
        (None, false) => {
            bail!("--checkpoint is required (or --untrained for a latency benchmark)")
        }
    })
}

/// The split's keyframes in time order, the first `--max-frames`.
fn keyframes(a: &InferArgs, ds: &Dataset, root: &Path) -> Result<Vec<String>> {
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
    Ok(tokens)
}

/// The second thread: each keyframe read (at its release, with a period) and refined, sent
/// down a queue of one; stops at the first error, sent as well.
fn read_and_refine(
    ds: &Dataset,
    tokens: &[String],
    opts: &FrameOptions,
    rc: &RefineConfig,
    period: Option<std::time::Duration>,
    t_all: Instant,
    tx: &std::sync::mpsc::SyncSender<Result<Refined>>,
) {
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
}

/// Views, generator and recovery: the enhanced cloud of one keyframe.
fn enhance(
    a: &InferArgs,
    g: &Generator,
    r: &Refined,
    device: &Device,
    laps: &mut Laps,
) -> Result<HyperCloud> {
    let cond = condition_batch(&[&r.cloud], &g.cfg.views)?;
    let stand_in = a.untrained.then(|| cond.data.clone());
    laps.lap(Stage::Views);
    let (pred, _) = g.predict_from(cond, &[r.token.as_str()], device)?;
    laps.lap(Stage::Generator);
    let views = stand_in.as_deref().unwrap_or(&pred);
    let rec = recover(views, &r.cloud, &g.cfg.views, &g.cfg.recovery)?;
    laps.lap(Stage::Recovery);
    Ok(rec.cloud)
}

/// Voxelize, detector and decode: one keyframe's boxes in global coordinates.
fn detect(
    model: &DetectorNet,
    cloud: HyperCloud,
    token: &str,
    pose: &Pose,
    device: &Device,
    laps: &mut Laps,
) -> Result<Vec<EvalBox>> {
    let sample = DetSample {
        sample_token: token.to_string(),
        cloud,
        boxes: Vec::new(),
    };
    let feats: Vec<PointFeatures> = sample.point_features();
    let voxels = model.voxelize(&[&feats])?;
    laps.lap(Stage::Voxelize);
    if voxels.is_empty() {
        laps.lap(Stage::Detector);
        laps.lap(Stage::Decode);
        return Ok(Vec::new());
    }
    let o = model.forward(&voxels, device)?;
    // The outputs are lazy until read: decode forces the network; the split between the two
    // is where the first tensor is read.
    laps.lap(Stage::Detector);
    let d = decode::decode(&model.config, &o)?;
    laps.lap(Stage::Decode);
    Ok(d.into_iter()
        .next()
        .unwrap_or_default()
        .iter()
        .map(|x| to_eval_box(token, x, pose))
        .collect())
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
