//! Training and inference samples: a keyframe's radar cloud (single sweep or refined, from the
//! refinement cache when it has the keyframe) and its ground-truth boxes in the keyframe ego
//! frame.

use anyhow::{Context, Result};
use hyperdet_data::cloud::{HyperCloud, Origin};
use hyperdet_data::geometry::Pose;
use hyperdet_data::refine::{RefineConfig, refine};
use hyperdet_data::{Dataset, FrameOptions};
use hyperdet_det::sample::{DetSample, GtBox};
use rayon::prelude::*;

use super::config::{DataConfig, InputKind};
use crate::refine_cmd::cache_path;

/// The refinement the input kind asks for.
pub fn refine_config(data: &DataConfig) -> RefineConfig {
    match data.input {
        InputKind::SingleSweep => RefineConfig::single_sweep(),
        InputKind::Refined => data.refine.clone(),
    }
}

/// A keyframe's cloud from the cache: measured points only (pseudo-radar targets dropped).
fn from_cache(data: &DataConfig, token: &str) -> Option<HyperCloud> {
    let dir = data.cache.as_ref()?;
    let (cloud, _) = hyperdet_data::cloud_file::read(&cache_path(dir, token)).ok()?;
    let keep: Vec<bool> = cloud
        .points
        .iter()
        .map(|p| p.origin != Origin::Pseudo)
        .collect();
    Some(cloud.filtered(&keep))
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
    let opts = FrameOptions {
        radar_window_s: rc.window_s,
        load_lidar: false,
        ..FrameOptions::default()
    };
    tokens
        .par_iter()
        .map(|tok| {
            let frame = ds
                .frame(tok, &opts)
                .with_context(|| format!("keyframe {tok}"))?;
            let cloud = match (data.input, from_cache(data, tok)) {
                (InputKind::Refined, Some(c)) => c,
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
