//! Training and inference samples: a keyframe's radar cloud (single sweep or refined, from the
//! keyed refinement cache when `data.cache` is set and lists the keyframe; or the hyper cloud
//! from the enhanced-cloud cache `data.enhanced`) and its
//! ground-truth boxes in the keyframe ego frame.
//!
//! The cache is opened with the key this run needs (the dataset's identity and `data.refine`;
//! the pseudo-radar target parameters do not matter, those points are dropped): a cache built
//! under other parameters, an unfinished one, or a corrupt listed entry is an error naming the
//! cache or file and the `hyperdet refine` command that rebuilds it (docs/cache.md).

use anyhow::{Context, Result};
use hyperdet_data::Dataset;
use hyperdet_data::cloud::{HyperCloud, Origin};
use hyperdet_data::geometry::Pose;
use hyperdet_data::refine::cache::{CacheKey, DatasetId, MEASURED_FIELDS, RefineCache, RefineKey};
use hyperdet_data::refine::{RefineConfig, refine};
use hyperdet_det::sample::{DetSample, GtBox};
use rayon::prelude::*;

use super::config::{DataConfig, InputKind};
use crate::generator::data::{EnhancedCache, open_enhanced_for};

/// The refinement the input kind asks for.
pub fn refine_config(data: &DataConfig) -> RefineConfig {
    match data.input {
        InputKind::SingleSweep => RefineConfig::single_sweep(),
        InputKind::Refined | InputKind::Hyper => data.refine.clone(),
    }
}

/// The enhanced-cloud cache of a hyper-input config, checked against this dataset and
/// `data.refine`.
pub fn open_enhanced(ds: &Dataset, data: &DataConfig) -> Result<Option<EnhancedCache>> {
    match (data.input, &data.enhanced) {
        (InputKind::Hyper, Some(dir)) => Ok(Some(open_enhanced_for(ds, &data.refine, dir)?)),
        _ => Ok(None),
    }
}

/// The refinement cache of a refined-input config, opened and checked against the key this
/// run needs; `None` without a cache (or for the single-sweep input, which never reads one).
pub fn open_cache(ds: &Dataset, data: &DataConfig) -> Result<Option<RefineCache>> {
    let (InputKind::Refined, Some(dir)) = (data.input, data.cache.as_ref()) else {
        return Ok(None);
    };
    let wanted = RefineKey {
        dataset: DatasetId::of(ds)?,
        refine: data.refine.clone(),
        targets: None,
    };
    Ok(Some(RefineCache::open_matching(
        dir,
        &wanted,
        Some(MEASURED_FIELDS),
    )?))
}

/// A keyframe's cloud from the cache: measured points only (pseudo-radar targets dropped).
fn from_cache(cache: &RefineCache, token: &str) -> Result<HyperCloud> {
    let (cloud, _) = cache.read(token)?;
    let keep: Vec<bool> = cloud
        .points
        .iter()
        .map(|p| p.origin != Origin::Pseudo)
        .collect();
    Ok(cloud.filtered(&keep))
}

/// Builds the samples of `tokens` in parallel (order kept), each with its keyframe's
/// global-from-ego pose. `classes` are the training classes;
/// boxes of other classes, or with fewer than `min_box_points` points, are left out.
pub fn load_samples(
    ds: &Dataset,
    tokens: &[&str],
    data: &DataConfig,
    classes: &[String],
) -> Result<Vec<(DetSample, Pose)>> {
    let rc = refine_config(data);
    let opts = rc.frame_options(false);
    let cache = open_cache(ds, data)?;
    let enhanced = open_enhanced(ds, data)?;
    tokens
        .par_iter()
        .map(|tok| {
            let frame = ds
                .frame(tok, &opts)
                .with_context(|| format!("keyframe {tok}"))?;
            let cloud = match (&enhanced, &cache) {
                (Some(e), _) => {
                    if !e.contains(tok) {
                        anyhow::bail!(
                            "keyframe {tok} is not in the enhanced cache {} (write it: {})",
                            e.dir().display(),
                            e.manifest().key.rebuild_command(e.dir())
                        );
                    }
                    e.read(tok)?.0
                }
                (None, Some(c)) if c.contains(tok) => from_cache(c, tok)?,
                _ => refine(&frame, &rc).cloud,
            };
            let boxes = frame
                .annotations
                .iter()
                .filter(|a| a.num_lidar_pts + a.num_radar_pts >= data.min_box_points)
                .filter_map(|a| {
                    let class = classes.iter().position(|c| Some(c.as_str()) == a.class)?;
                    Some(GtBox {
                        bbox: a.box_ego,
                        class,
                    })
                })
                .collect();
            Ok((
                DetSample {
                    sample_token: tok.to_string(),
                    cloud,
                    boxes,
                },
                frame.global_from_ego,
            ))
        })
        .collect()
}
