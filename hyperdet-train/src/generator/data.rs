//! The generator's keyframes: the refined cloud `P~` and, for training and the Table 3
//! metrics, the pseudo-radar target `P_tar = P~ (+) F~` with the boxes it was built from. From
//! the keyed refinement cache when `data.cache` is set and lists the keyframe, else refined
//! (and targets built) on the fly with the same parameters.
//!
//! The enhanced-cloud cache (`hyperdet enhance`) is the project's [`Cache`] with
//! [`EnhanceKey`]: the source refinement's key, the views, the formulation and its sampler,
//! recovery, the sampling seed and a hash of the generator checkpoint. Its readers (the
//! detector's `data.input = "hyper"`) check the parts they depend on.

use anyhow::{Context, Result};
use hyperdet_data::Dataset;
use hyperdet_data::cloud::{HyperCloud, Origin};
use hyperdet_data::geometry::Box3;
use hyperdet_data::refine::cache::{
    Cache, CacheKey, DatasetId, MEASURED_FIELDS, RefineCache, RefineKey,
};
use hyperdet_data::refine::{RefineConfig, TargetConfig, build_targets, refine};
use hyperdet_gen::recovery::{RecoveryConfig, RecoveryStats};
use hyperdet_gen::views::ViewConfig;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

use super::config::{Formulation, GenData};

/// One keyframe as the generator sees it.
#[derive(Debug, Clone)]
pub struct GenFrame {
    pub token: String,
    /// `P_tar` (measured then pseudo points) when targets were asked for, else `P~`.
    pub cloud: HyperCloud,
    /// The boxes targets are built from (ego frame): annotations with a class, without
    /// `targets.exclude_categories`.
    pub boxes: Vec<Box3>,
}

/// The refinement key of `data` on `ds` (with its targets).
pub fn refine_key(ds: &Dataset, data: &GenData) -> Result<RefineKey> {
    Ok(RefineKey {
        dataset: DatasetId::of(ds)?,
        refine: data.refine.clone(),
        targets: Some(data.targets.clone()),
    })
}

/// Opens `data.cache` (if set) checked against this run's key: the whole key when targets are
/// needed, the measured fields otherwise.
fn open_cache(ds: &Dataset, data: &GenData, with_targets: bool) -> Result<Option<RefineCache>> {
    let Some(dir) = &data.cache else {
        return Ok(None);
    };
    let key = refine_key(ds, data)?;
    let fields = (!with_targets).then_some(MEASURED_FIELDS);
    Ok(Some(RefineCache::open_matching(dir, &key, fields)?))
}

/// The boxes of a frame that pseudo-radar targets are built from.
fn target_boxes(frame: &hyperdet_data::Frame, targets: &TargetConfig) -> Vec<Box3> {
    frame
        .annotations
        .iter()
        .filter(|a| a.class.is_some() && !targets.exclude_categories.contains(&a.category))
        .map(|a| a.box_ego)
        .collect()
}

/// Loads `tokens` in parallel (order kept). `with_targets`: `P_tar` (needs the LiDAR when the
/// cache does not list the keyframe), else `P~` only (no LiDAR read).
pub fn load_frames(
    ds: &Dataset,
    tokens: &[&str],
    data: &GenData,
    with_targets: bool,
) -> Result<Vec<GenFrame>> {
    let cache = open_cache(ds, data, with_targets)?;
    tokens
        .par_iter()
        .map(|tok| {
            let cached = cache.as_ref().filter(|c| c.contains(tok));
            let opts = data.refine.frame_options(with_targets && cached.is_none());
            let frame = ds
                .frame(tok, &opts)
                .with_context(|| format!("keyframe {tok}"))?;
            let boxes = target_boxes(&frame, &data.targets);
            let cloud = match cached {
                Some(c) => {
                    let (cloud, _) = c.read(tok)?;
                    if with_targets {
                        cloud
                    } else {
                        measured_only(&cloud)
                    }
                }
                None => {
                    let r = refine(&frame, &data.refine);
                    if with_targets {
                        build_targets(&frame, &r.cloud, &data.targets)
                            .with_context(|| format!("targets of keyframe {tok}"))?
                            .0
                    } else {
                        r.cloud
                    }
                }
            };
            Ok(GenFrame {
                token: tok.to_string(),
                cloud,
                boxes,
            })
        })
        .collect()
}

/// The measured returns of a cloud (pseudo and generated points dropped).
pub fn measured_only(cloud: &HyperCloud) -> HyperCloud {
    let keep: Vec<bool> = cloud
        .points
        .iter()
        .map(|p| p.origin == Origin::Measured)
        .collect();
    cloud.filtered(&keep)
}

/// How the generated points of an enhanced cache were made.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeneratorKey {
    /// `edm`, `flow` or `consistency` (a distilled one-step student).
    pub model: String,
    pub views: ViewConfig,
    /// Network evaluations per view.
    pub nfe: usize,
    /// The sampler's settings as the config gives them (JSON of its section).
    pub sampler: serde_json::Value,
    pub recovery: RecoveryConfig,
    pub sample_seed: u64,
    /// Whether the EMA weights sampled.
    pub ema: bool,
    /// FNV-1a of the checkpoint file's bytes.
    pub checkpoint: String,
}

/// The key of an enhanced-cloud cache.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnhanceKey {
    /// The refinement the condition came from (targets not needed: `None`).
    pub source: RefineKey,
    pub generator: GeneratorKey,
}

/// The fields of an [`EnhanceKey`] a reader that knows only its refinement (the detector)
/// checks.
pub const SOURCE_FIELDS: &[&str] = &["source"];

/// What one enhanced entry records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnhanceEntry {
    /// Measured returns (the cloud's first points; generated points follow).
    pub measured_points: usize,
    pub generated_points: usize,
    pub recovery: RecoveryStats,
}

impl CacheKey for EnhanceKey {
    const KIND: &'static str = "enhanced";
    type Entry = EnhanceEntry;
    fn rebuild_command(&self, dir: &Path) -> String {
        format!(
            "hyperdet enhance <GEN_CONFIG> --data {} --out {} (with a config whose data.refine matches this key)",
            self.source.dataset.root.display(),
            dir.display()
        )
    }
}

/// The enhanced-cloud cache.
pub type EnhancedCache = Cache<EnhanceKey>;

/// Opens an enhanced cache for a reader that needs `P~` of `ds` refined with `refine`.
pub fn open_enhanced_for(ds: &Dataset, refine: &RefineConfig, dir: &Path) -> Result<EnhancedCache> {
    let wanted = EnhanceKey {
        source: RefineKey {
            dataset: DatasetId::of(ds)?,
            refine: refine.clone(),
            targets: None,
        },
        generator: GeneratorKey::default(),
    };
    Ok(EnhancedCache::open_matching(
        dir,
        &wanted,
        Some(SOURCE_FIELDS),
    )?)
}

/// The model name a formulation's samples are recorded under.
pub fn model_name(f: Formulation) -> &'static str {
    f.name()
}
