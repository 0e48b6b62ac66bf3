//! Detector configuration (TOML / JSON through serde; unknown keys are errors). Defaults follow
//! OpenPCDet's VoxelNeXt and CenterPoint nuScenes configs with a radar grid (ALGORITHMS.md
//! section 7); CPU configs shrink channels and grids here, never in code.

use serde::{Deserialize, Serialize};

use crate::loss::DEFAULT_CODE_WEIGHTS;
use crate::voxel::VoxelGrid;
use hyperdet_data::omnihd::DETECTION_CLASSES as OMNIHD_CLASSES;
use hyperdet_data::truckscenes::categories::DETECTION_CLASSES;

use super::ModelError;

/// Which detector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    /// Fully sparse VoxelNeXt (Chen et al., CVPR 2023).
    VoxelNeXt,
    /// Voxel CenterPoint (Yin et al., CVPR 2021).
    CenterPoint,
}

/// CenterPoint's dense BEV backbone (OpenPCDet `BaseBEVBackbone`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevBackboneConfig {
    pub layer_nums: Vec<usize>,
    pub layer_strides: Vec<usize>,
    pub num_filters: Vec<usize>,
    pub upsample_strides: Vec<usize>,
    pub num_upsample_filters: Vec<usize>,
}

impl Default for BevBackboneConfig {
    fn default() -> Self {
        Self {
            layer_nums: vec![5, 5],
            layer_strides: vec![1, 2],
            num_filters: vec![128, 256],
            upsample_strides: vec![1, 2],
            num_upsample_filters: vec![256, 256],
        }
    }
}

/// Target assignment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetConfig {
    /// CenterNet radius overlap (OpenPCDet `GAUSSIAN_OVERLAP`).
    pub min_overlap: f64,
    /// Smallest Gaussian radius in BEV cells (`MIN_RADIUS`).
    pub min_radius: usize,
}

impl Default for TargetConfig {
    fn default() -> Self {
        Self {
            min_overlap: 0.1,
            min_radius: 2,
        }
    }
}

/// Loss weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    pub hm_weight: f64,
    pub loc_weight: f64,
    /// Per code of `[dx, dy, z, log l, log w, log h, cos, sin, vx, vy]`.
    pub code_weights: Vec<f32>,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            hm_weight: 1.0,
            loc_weight: 0.25,
            code_weights: DEFAULT_CODE_WEIGHTS.to_vec(),
        }
    }
}

/// Decoding and NMS (OpenPCDet `POST_PROCESSING`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecodeConfig {
    /// Candidates per head and sample before NMS (`MAX_OBJ_PER_SAMPLE` / `K`).
    pub top_k: usize,
    pub score_threshold: f64,
    pub nms_iou: f64,
    pub nms_pre_max: usize,
    pub nms_post_max: usize,
    /// Boxes per sample after merging the heads (the submission allows 500).
    pub max_per_sample: usize,
}

impl Default for DecodeConfig {
    fn default() -> Self {
        Self {
            top_k: 500,
            score_threshold: 0.1,
            nms_iou: 0.2,
            nms_pre_max: 1000,
            nms_post_max: 83,
            max_per_sample: 500,
        }
    }
}

/// A detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectorConfig {
    pub arch: Arch,
    #[serde(default)]
    pub grid: VoxelGrid,
    /// Detection classes per head (TruckScenes names); classes left out are not predicted.
    #[serde(default = "default_groups")]
    pub class_groups: Vec<Vec<String>>,
    /// Channels of the sparse stages (strides 1, 2, 4, 8, 16, 32); CenterPoint uses the first
    /// four.
    #[serde(default = "default_channels")]
    pub backbone_channels: Vec<usize>,
    /// Residual blocks per sparse stage.
    #[serde(default = "default_blocks")]
    pub blocks_per_stage: usize,
    /// Channels of the sparse BEV neck and heads (VoxelNeXt) or the shared head conv
    /// (CenterPoint).
    #[serde(default = "default_head_channels")]
    pub head_channels: usize,
    /// Batch-norm running-statistics momentum (OpenPCDet: 0.01; short CPU runs need more, e.g.
    /// 0.1, or the running statistics used at inference lag the trained weights).
    #[serde(default = "default_bn_momentum")]
    pub bn_momentum: f64,
    /// CenterPoint only.
    #[serde(default)]
    pub bev_backbone: BevBackboneConfig,
    #[serde(default)]
    pub target: TargetConfig,
    #[serde(default)]
    pub loss: LossConfig,
    #[serde(default)]
    pub decode: DecodeConfig,
}

fn default_groups() -> Vec<Vec<String>> {
    // OpenPCDet's nuScenes grouping carried to the TruckScenes classes.
    [
        vec!["car"],
        vec!["truck", "other_vehicle"],
        vec!["bus", "trailer"],
        vec!["barrier"],
        vec!["motorcycle", "bicycle"],
        vec!["pedestrian", "traffic_cone"],
        vec!["traffic_sign", "animal"],
    ]
    .into_iter()
    .map(|g| g.into_iter().map(String::from).collect())
    .collect()
}

fn default_channels() -> Vec<usize> {
    vec![16, 32, 64, 128, 128, 128]
}

fn default_blocks() -> usize {
    2
}

fn default_head_channels() -> usize {
    128
}

fn default_bn_momentum() -> f64 {
    0.01
}

/// The feature-map stride of both detectors' heads.
pub const OUT_STRIDE: usize = 8;

impl DetectorConfig {
    /// The defaults of `arch`.
    pub fn new(arch: Arch) -> Self {
        Self {
            arch,
            grid: VoxelGrid::default(),
            class_groups: default_groups(),
            backbone_channels: default_channels(),
            blocks_per_stage: default_blocks(),
            head_channels: match arch {
                Arch::VoxelNeXt => 128,
                Arch::CenterPoint => 64,
            },
            bn_momentum: default_bn_momentum(),
            bev_backbone: BevBackboneConfig::default(),
            target: TargetConfig::default(),
            loss: LossConfig::default(),
            decode: DecodeConfig::default(),
        }
    }

    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |key: &str, why: String| {
            Err(ModelError::Config {
                key: key.to_string(),
                why,
            })
        };
        let shape = self.grid.shape().map_err(|e| ModelError::Config {
            key: "grid".into(),
            why: e.to_string(),
        })?;
        let [_, h, w] = shape;
        if h % (OUT_STRIDE * 4) != 0 || w % (OUT_STRIDE * 4) != 0 {
            return bad(
                "grid",
                format!(
                    "the y, x cell counts ({h}, {w}) must be multiples of 32 (stride 32 stages)"
                ),
            );
        }
        if self.class_groups.is_empty() || self.class_groups.iter().any(|g| g.is_empty()) {
            return bad("class_groups", "needs at least one non-empty group".into());
        }
        let mut seen = std::collections::HashSet::new();
        for g in &self.class_groups {
            for c in g {
                // TruckScenes' classes or OmniHD-Scenes' (car, pedestrian, rider, large_vehicle).
                if !DETECTION_CLASSES.contains(&c.as_str()) && !OMNIHD_CLASSES.contains(&c.as_str())
                {
                    return bad(
                        "class_groups",
                        format!(
                            "unknown class {c:?} (known: TruckScenes {}; OmniHD-Scenes {})",
                            DETECTION_CLASSES.join(", "),
                            OMNIHD_CLASSES.join(", ")
                        ),
                    );
                }
                if !seen.insert(c.clone()) {
                    return bad("class_groups", format!("class {c:?} appears twice"));
                }
            }
        }
        let need = match self.arch {
            Arch::VoxelNeXt => 6,
            Arch::CenterPoint => 4,
        };
        if self.backbone_channels.len() != need || self.backbone_channels.contains(&0) {
            return bad(
                "backbone_channels",
                format!("needs {need} positive values for {:?}", self.arch),
            );
        }
        if self.arch == Arch::VoxelNeXt
            && (self.backbone_channels[3] != self.backbone_channels[4]
                || self.backbone_channels[4] != self.backbone_channels[5])
        {
            return bad(
                "backbone_channels",
                "the stride-8, 16 and 32 stages must have equal channels (their BEV features are summed)"
                    .into(),
            );
        }
        if !(self.bn_momentum > 0.0 && self.bn_momentum <= 1.0) {
            return bad("bn_momentum", format!("{} not in (0, 1]", self.bn_momentum));
        }
        if self.head_channels == 0 {
            return bad("head_channels", "must be positive".into());
        }
        if self.arch == Arch::CenterPoint {
            let b = &self.bev_backbone;
            let n = b.layer_nums.len();
            if n == 0
                || [
                    b.layer_strides.len(),
                    b.num_filters.len(),
                    b.upsample_strides.len(),
                    b.num_upsample_filters.len(),
                ]
                .iter()
                .any(|&l| l != n)
            {
                return bad(
                    "bev_backbone",
                    "all five lists need the same non-zero length".into(),
                );
            }
            if b.layer_strides.contains(&0)
                || b.num_filters.contains(&0)
                || b.upsample_strides.contains(&0)
                || b.num_upsample_filters.contains(&0)
            {
                return bad(
                    "bev_backbone",
                    "strides and filters must be positive".into(),
                );
            }
            // every block's output must come back to the stride-8 map
            let mut s = 1;
            for i in 0..n {
                s *= b.layer_strides[i];
                if s != b.upsample_strides[i] {
                    return bad(
                        "bev_backbone",
                        format!(
                            "block {i}: cumulative stride {s} must equal its upsample stride {}",
                            b.upsample_strides[i]
                        ),
                    );
                }
            }
            centerpoint_depth(shape[0])?;
        }
        let t = &self.target;
        if !(t.min_overlap > 0.0 && t.min_overlap < 1.0) {
            return bad(
                "target.min_overlap",
                format!("{} not in (0, 1)", t.min_overlap),
            );
        }
        let l = &self.loss;
        if l.code_weights.len() != 10 || l.code_weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return bad(
                "loss.code_weights",
                "needs 10 finite non-negative weights".into(),
            );
        }
        if !(l.hm_weight.is_finite()
            && l.hm_weight >= 0.0
            && l.loc_weight.is_finite()
            && l.loc_weight >= 0.0)
        {
            return bad("loss", "weights must be finite and non-negative".into());
        }
        let d = &self.decode;
        if d.top_k == 0 || d.nms_pre_max == 0 || d.nms_post_max == 0 || d.max_per_sample == 0 {
            return bad(
                "decode",
                "top_k, nms_pre_max, nms_post_max, max_per_sample must be positive".into(),
            );
        }
        if d.max_per_sample > 500 {
            return bad(
                "decode.max_per_sample",
                "the submission format allows at most 500".into(),
            );
        }
        if !(0.0..=1.0).contains(&d.score_threshold) || !(0.0..=1.0).contains(&d.nms_iou) {
            return bad(
                "decode",
                "score_threshold and nms_iou must be in [0, 1]".into(),
            );
        }
        Ok(())
    }

    /// `(group, index in group)` of a detection class, if predicted.
    pub fn class_slot(&self, class: &str) -> Option<(usize, usize)> {
        self.class_groups
            .iter()
            .enumerate()
            .find_map(|(g, cs)| cs.iter().position(|c| c == class).map(|i| (g, i)))
    }

    /// The BEV cell size of the heads, metres `[x, y]`.
    pub fn bev_cell(&self) -> [f64; 2] {
        [
            self.grid.voxel_size[0] * OUT_STRIDE as f64,
            self.grid.voxel_size[1] * OUT_STRIDE as f64,
        ]
    }

    /// The heads' BEV map shape `[h, w]`.
    pub fn bev_shape(&self) -> Result<[usize; 2], ModelError> {
        let [_, h, w] = self.grid.shape().map_err(|e| ModelError::Config {
            key: "grid".into(),
            why: e.to_string(),
        })?;
        Ok([h / OUT_STRIDE, w / OUT_STRIDE])
    }
}

/// Depth of CenterPoint's volume after its stride-8 backbone and the z-compressing `conv_out`
/// (OpenPCDet `VoxelResBackBone8x`: three (3, s2, p1) stages, conv4 with z padding 0, then
/// (3, 1, 1) stride (2, 1, 1)); an error where the grid is too thin.
pub fn centerpoint_depth(d: usize) -> Result<usize, ModelError> {
    let conv = |n: usize, p: usize| -> Option<usize> {
        let padded = n + 2 * p;
        (padded >= 3).then(|| (padded - 3) / 2 + 1)
    };
    let out = conv(d, 1)
        .and_then(|d| conv(d, 1))
        .and_then(|d| conv(d, 0))
        .and_then(|d| conv(d, 0));
    out.ok_or_else(|| ModelError::Config {
        key: "grid".into(),
        why: format!(
            "{d} z cells are too few for CenterPoint's backbone (needs at least 25; e.g. 8 m at 0.25 m gives 32)"
        ),
    })
}
