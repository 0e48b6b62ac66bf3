//! `hyperdet refine`, `hyperdet quality` and `hyperdet bench refine`: radar refinement and
//! pseudo-radar targets for every keyframe into a cache, the Table 2 analog, and per-step
//! timings (paper Sec. 3.3-3.4).

use crate::run::progress::bar;
use anyhow::{Context, Result, bail};
use hyperdet_data::refine::cache::{DatasetId, Previous, RefineCache, RefineEntry, RefineKey};
use hyperdet_data::refine::{
    LidarReference, QualityConfig, QualityCounts, RefineConfig, TargetConfig, build_targets,
    frame_counts, lidar_reference, refine,
};
use hyperdet_data::stats::median;
use hyperdet_data::{Dataset, Frame, FrameOptions};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything `refine` and `quality` read from a config file (all sections optional).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RefineJobConfig {
    pub refine: RefineConfig,
    pub targets: TargetConfig,
    pub quality: QualityConfig,
}

impl RefineJobConfig {
    /// Reads a TOML file; unknown keys and impossible values are errors naming the key.
    pub fn load(path: Option<&Path>) -> Result<Self> {
        let cfg: Self = match path {
            None => Self::default(),
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("reading config {}", p.display()))?;
                toml::from_str(&text).with_context(|| format!("config {}", p.display()))?
            }
        };
        cfg.check()?;
        Ok(cfg)
    }

    pub fn check(&self) -> Result<()> {
        self.refine
            .check()
            .map_err(|e| anyhow::anyhow!("refine: {e}"))?;
        self.targets.check().map_err(|e| anyhow::anyhow!("{e}"))?;
        let d = self.quality.delta;
        if !(d.is_finite() && d > 0.0) {
            bail!("quality.delta must be a positive distance in metres, got {d}");
        }
        if let Some(r) = self.quality.max_range
            && (r.is_nan() || r <= 0.0)
        {
            bail!("quality.max_range must be positive (leave it out for every range), got {r}");
        }
        Ok(())
    }

    /// The frame options of this job (the radar window is `refine.window_s`).
    fn frame_options(&self, lidar: bool) -> FrameOptions {
        self.refine.frame_options(lidar)
    }
}

fn open(root: &Path) -> Result<Dataset> {
    Dataset::open(root).with_context(|| format!("opening dataset {}", root.display()))
}

fn keyframes<'a>(ds: &'a Dataset, split: Option<&str>) -> Result<Vec<&'a str>> {
    Ok(match split {
        Some(s) => ds.split_keyframes(s)?,
        None => ds.keyframes(),
    })
}

#[derive(clap::Args)]
pub struct RefineArgs {
    /// Dataset root.
    pub root: PathBuf,
    /// Cache directory (one `<sample_token>.hdcl` per keyframe plus `manifest.json`; see
    /// docs/cache.md).
    #[arg(long)]
    pub out: PathBuf,
    /// TOML config with `[refine]`, `[targets]` sections (defaults: the paper's).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Only the keyframes of this split.
    #[arg(long)]
    pub split: Option<String>,
    /// Skip the pseudo-radar targets (refined clouds only; no LiDAR is read).
    #[arg(long)]
    pub no_targets: bool,
}

/// `hyperdet refine`: builds (or continues) the keyed refinement cache of `a.root` in `a.out`
/// ([`RefineCache`]): entries of the same key are kept, a corrupt one is rebuilt with a printed
/// message, a cache of another key is rebuilt entirely (said once).
pub fn refine_main(a: &RefineArgs) -> Result<()> {
    let cfg = RefineJobConfig::load(a.config.as_deref())?;
    let ds = open(&a.root)?;
    refine_into(&ds, &cfg, a.split.as_deref(), &a.out, a.no_targets)
}

/// The work of `hyperdet refine` on an open dataset: the keyframes of `split` (all without
/// one) into the keyed cache `out`, with pseudo-radar targets unless `no_targets`.
pub fn refine_into(
    ds: &Dataset,
    cfg: &RefineJobConfig,
    split: Option<&str>,
    out: &Path,
    no_targets: bool,
) -> Result<()> {
    let keys = keyframes(ds, split)?;
    let key = RefineKey {
        dataset: DatasetId::of(ds)?,
        refine: cfg.refine.clone(),
        targets: (!no_targets).then(|| cfg.targets.clone()),
    };
    let (mut cache, previous) = RefineCache::create(out, &key, split, &keys)?;
    if let Previous::Replaced(why) = &previous {
        eprintln!("{}: {why}; rebuilding every entry", out.display());
    }
    let opts = cfg.frame_options(!no_targets);
    let pb = bar(keys.len() as u64, false, "refine");
    let t0 = Instant::now();
    let results: Vec<Result<(bool, usize, usize)>> = keys
        .par_iter()
        .map(|tok| {
            // Resume: an entry of the same key is kept; a broken one is said and rebuilt.
            match cache.read(tok) {
                Ok(_) => {
                    pb.inc(1);
                    return Ok((false, 0, 0));
                }
                Err(e) => {
                    if previous == Previous::SameKey && RefineCache::entry_path(out, tok).exists() {
                        pb.println(format!("rebuilding: {e}"));
                    }
                }
            }
            let frame = ds
                .frame(tok, &opts)
                .with_context(|| format!("keyframe {tok}"))?;
            let r = refine(&frame, &cfg.refine);
            let n_ref = r.cloud.len();
            let (cloud, target_stats) = if no_targets {
                (r.cloud, None)
            } else {
                let (c, s) = build_targets(&frame, &r.cloud, &cfg.targets)
                    .with_context(|| format!("targets of keyframe {tok}"))?;
                (c, Some(s))
            };
            let entry = RefineEntry {
                scene: frame.scene_name.clone(),
                refined_points: n_ref,
                validate: r.validate,
                compensate: r.compensate,
                target_stats,
            };
            cache.write(tok, &cloud, &entry)?;
            pb.inc(1);
            Ok((true, n_ref, cloud.len() - n_ref))
        })
        .collect();
    pb.finish_and_clear();
    let mut written = 0;
    let mut refined = 0;
    let mut pseudo = 0;
    for r in results {
        let (w, n, p) = r?;
        written += usize::from(w);
        refined += n;
        pseudo += p;
    }
    cache.finish()?;
    eprintln!(
        "{} keyframes ({} written, {} reused) in {:.1} s; {} refined returns, {} pseudo points (new entries); key {}",
        keys.len(),
        written,
        keys.len() - written,
        t0.elapsed().as_secs_f64(),
        refined,
        pseudo,
        cache.manifest().key_hash
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct QualityArgs {
    pub root: PathBuf,
    #[arg(long)]
    pub split: Option<String>,
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// The three stages of Table 2, with pooled counts.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct QualityReport {
    pub keyframes: usize,
    pub delta_m: f32,
    /// `None`: every range.
    pub max_range_m: Option<f32>,
    pub lidar_reference: LidarReference,
    pub accumulated: QualityCounts,
    pub validated: QualityCounts,
    pub compensated: QualityCounts,
}

/// The paper's Table 2 (TruckScenes).
pub const PAPER_TABLE2: [(&str, f64, f64); 4] = [
    ("unsupported ratio", 0.4349, 0.4118),
    ("F-score", 0.6648, 0.6781),
    ("FG/Box", 12.1246, 12.4612),
    ("FG ratio", 0.0174, 0.0199),
];

pub fn quality_report(
    ds: &Dataset,
    keys: &[&str],
    cfg: &RefineJobConfig,
    progress: bool,
) -> Result<QualityReport> {
    let opts = cfg.frame_options(true);
    let pb = bar(keys.len() as u64, !progress, "quality");
    let per: Vec<Result<[QualityCounts; 3]>> = keys
        .par_iter()
        .map(|tok| {
            let frame: Frame = ds
                .frame(tok, &opts)
                .with_context(|| format!("keyframe {tok}"))?;
            let lidar = lidar_reference(&frame, &cfg.quality, &cfg.targets)
                .with_context(|| format!("keyframe {tok}: ground removal"))?;
            let stage = |validation: bool, compensation: bool| {
                let rc = RefineConfig {
                    validation,
                    compensation,
                    ..cfg.refine.clone()
                };
                frame_counts(&frame, &refine(&frame, &rc).cloud, &lidar, &cfg.quality)
            };
            let out = [stage(false, false), stage(true, false), stage(true, true)];
            pb.inc(1);
            Ok(out)
        })
        .collect();
    pb.finish_and_clear();
    let mut rep = QualityReport {
        keyframes: keys.len(),
        delta_m: cfg.quality.delta,
        max_range_m: cfg.quality.max_range,
        lidar_reference: cfg.quality.lidar_reference,
        ..Default::default()
    };
    for r in per {
        let [a, b, c] = r?;
        rep.accumulated += a;
        rep.validated += b;
        rep.compensated += c;
    }
    Ok(rep)
}

pub fn render_quality(rep: &QualityReport) -> String {
    let (a, v, c) = (
        rep.accumulated.quality(),
        rep.validated.quality(),
        rep.compensated.quality(),
    );
    let mut s = format!(
        "input quality over {} keyframes (delta {} m, {}, LiDAR reference: {}; counts pooled)\n",
        rep.keyframes,
        rep.delta_m,
        rep.max_range_m
            .map_or_else(|| "all ranges".to_string(), |r| format!("within {r} m")),
        match rep.lidar_reference {
            LidarReference::All => "all points",
            LidarReference::Nonground => "nonground points",
        }
    );
    s += &format!(
        "{:<20} {:>12} {:>14} {:>14} | {:>10} {:>10}\n",
        "metric", "accumulated", "+validation", "+compensation", "paper", "paper"
    );
    let rows = [
        (
            PAPER_TABLE2[0],
            a.unsupported_ratio,
            v.unsupported_ratio,
            c.unsupported_ratio,
        ),
        (PAPER_TABLE2[1], a.f_score, v.f_score, c.f_score),
        (PAPER_TABLE2[2], a.fg_per_box, v.fg_per_box, c.fg_per_box),
        (PAPER_TABLE2[3], a.fg_ratio, v.fg_ratio, c.fg_ratio),
    ];
    for ((name, p0, p1), x, y, z) in rows {
        s += &format!("{name:<20} {x:>12.4} {y:>14.4} {z:>14.4} | {p0:>10.4} {p1:>10.4}\n");
    }
    s += &format!(
        "{:<20} {:>12.4} {:>14.4} {:>14.4} | (F = 2PR/(P+R), P = 1 - unsupported ratio)\n",
        "  F recall R", a.recall, v.recall, c.recall
    );
    s += "paper columns: accumulated -> +cross-sensor validation (first two rows); ego-motion aligned -> +Doppler compensation (last two)\n";
    s
}

pub fn quality_main(a: &QualityArgs) -> Result<()> {
    let cfg = RefineJobConfig::load(a.config.as_deref())?;
    let ds = open(&a.root)?;
    let keys = keyframes(&ds, a.split.as_deref())?;
    let rep = quality_report(&ds, &keys, &cfg, !a.json)?;
    if a.json {
        let q = serde_json::json!({
            "report": rep,
            "accumulated": rep.accumulated.quality(),
            "validated": rep.validated.quality(),
            "compensated": rep.compensated.quality(),
        });
        println!("{}", serde_json::to_string_pretty(&q)?);
    } else {
        print!("{}", render_quality(&rep));
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct BenchRefineArgs {
    pub root: PathBuf,
    /// Keyframes timed (the first N).
    #[arg(long, default_value_t = 20)]
    pub keyframes: usize,
    /// Repetitions per keyframe (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Per-step milliseconds per keyframe on one thread.
pub fn bench_refine_main(a: &BenchRefineArgs) -> Result<()> {
    let cfg = RefineJobConfig::load(a.config.as_deref())?;
    let ds = open(&a.root)?;
    let keys: Vec<&str> = ds
        .keyframes()
        .into_iter()
        .take(a.keyframes.max(1))
        .collect();
    let frames: Vec<Frame> = keys
        .iter()
        .map(|t| ds.frame(t, &cfg.frame_options(true)))
        .collect::<Result<_, _>>()?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let (mut acc, mut val, mut comp, mut tot, mut ground, mut targ) = (
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
    );
    let (mut sweeps, mut returns, mut lidar) = (0usize, 0usize, 0usize);
    pool.install(|| -> Result<()> {
        for f in &frames {
            sweeps += f.radar.len();
            returns += f.radar.iter().map(|s| s.cloud.points.len()).sum::<usize>();
            lidar += f.lidar.iter().map(|s| s.cloud.len()).sum::<usize>();
            let (mut a1, mut v1, mut c1, mut t1, mut g1, mut x1) = (
                Vec::new(),
                Vec::new(),
                Vec::new(),
                Vec::new(),
                Vec::new(),
                Vec::new(),
            );
            for _ in 0..a.repeat.max(1) {
                let r = refine(f, &cfg.refine);
                a1.push(r.times.accumulate_ms);
                v1.push(r.times.validate_ms);
                c1.push(r.times.compensate_ms);
                t1.push(r.times.total_ms());
                let t = Instant::now();
                let lk = hyperdet_data::refine::pseudo_radar::lidar_nonground(f, &cfg.targets)?;
                let g = t.elapsed().as_secs_f64() * 1e3;
                let t = Instant::now();
                let _ = hyperdet_data::refine::pseudo_radar::targets_from_lidar(
                    f,
                    &r.cloud,
                    &lk,
                    &cfg.targets,
                );
                x1.push(t.elapsed().as_secs_f64() * 1e3);
                let n = lk.xyz.len().max(1) as f64;
                g1.push(g * 1e5 / n);
            }
            acc.push(median(&a1));
            val.push(median(&v1));
            comp.push(median(&c1));
            tot.push(median(&t1));
            ground.push(median(&g1));
            targ.push(median(&x1));
        }
        Ok(())
    })?;
    let n = frames.len() as f64;
    println!(
        "{} keyframes, {:.1} radar sweeps and {:.0} returns per keyframe, {:.0} LiDAR points per keyframe; one thread; medians over keyframes of per-keyframe medians of {} runs",
        frames.len(),
        sweeps as f64 / n,
        returns as f64 / n,
        lidar as f64 / n,
        a.repeat
    );
    println!("accumulate       {:>8.3} ms/keyframe", median(&acc));
    println!("validate         {:>8.3} ms/keyframe", median(&val));
    println!("compensate       {:>8.3} ms/keyframe", median(&comp));
    println!("refine total     {:>8.3} ms/keyframe", median(&tot));
    println!(
        "ground removal   {:>8.3} ms/100k LiDAR points",
        median(&ground)
    );
    println!("targets (crop+transfer) {:>8.3} ms/keyframe", median(&targ));
    Ok(())
}
