//! Radar input refinement (paper Sec. 3.3): spatio-temporal accumulation, cross-sensor
//! validation and Doppler-guided motion compensation, each switchable in a [`RefineConfig`],
//! turning a [`Frame`]'s radar sweeps into the refined cloud `P~` in the keyframe ego frame.
//! Deterministic: the same frame and config give the same cloud.

pub mod accumulate;
pub mod cache;
pub mod compensate;
pub mod grid;
pub mod pseudo_radar;
pub mod quality;
pub mod validate;

pub use accumulate::{SensorVelocitySource, accumulate};
pub use compensate::{CompensateConfig, CompensateStats, IllConditioned, compensate};
pub use pseudo_radar::{TargetConfig, TargetStats, build_targets};
pub use quality::{
    LidarReference, Quality, QualityConfig, QualityCounts, frame_counts, lidar_in_range,
    lidar_reference,
};
pub use validate::{ChannelFov, FovConfig, FovTest, ValidateConfig, ValidateStats, validate};

use crate::cloud::HyperCloud;
use crate::dataset::{Frame, FrameOptions};
use std::time::Instant;

/// Which refinement steps run, and their parameters (defaults: paper Sec. 3.3).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RefineConfig {
    /// Accumulate all sweeps of the window; when off, only each radar's newest sweep is used
    /// (the single-sweep input of Table 1).
    pub accumulate: bool,
    /// Accumulation window ending at the keyframe, seconds (paper: 0.5 s, 10-11 sweeps).
    pub window_s: f64,
    pub sensor_velocity: SensorVelocitySource,
    /// Run cross-sensor validation.
    pub validation: bool,
    pub validate: ValidateConfig,
    /// Run Doppler-guided motion compensation.
    pub compensation: bool,
    pub compensate: CompensateConfig,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            accumulate: true,
            window_s: 0.5,
            sensor_velocity: SensorVelocitySource::EgoMotion,
            validation: true,
            validate: ValidateConfig::default(),
            compensation: true,
            compensate: CompensateConfig::default(),
        }
    }
}

impl RefineConfig {
    /// All steps off but accumulation: the "accumulated" row of Table 2.
    pub fn accumulated_only() -> Self {
        Self {
            validation: false,
            compensation: false,
            ..Self::default()
        }
    }

    /// One sweep per radar, nothing else.
    pub fn single_sweep() -> Self {
        Self {
            accumulate: false,
            ..Self::accumulated_only()
        }
    }

    /// The frame options a refinement with this config reads frames with: the radar window is
    /// [`RefineConfig::window_s`] (the one source of truth; callers never copy it by hand),
    /// keyframe LiDAR when `load_lidar` (targets, quality), everything else the defaults.
    pub fn frame_options(&self, load_lidar: bool) -> FrameOptions {
        FrameOptions {
            radar_window_s: self.window_s,
            load_lidar,
            ..FrameOptions::default()
        }
    }

    /// Checks every value; the error names the key.
    pub fn check(&self) -> Result<(), String> {
        if !(self.window_s.is_finite() && self.window_s >= 0.0) {
            return Err(format!(
                "window_s must be a non-negative number, got {}",
                self.window_s
            ));
        }
        self.validate.check()?;
        self.compensate.check()
    }
}

/// Milliseconds spent in each step.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct StepTimes {
    pub accumulate_ms: f64,
    pub validate_ms: f64,
    pub compensate_ms: f64,
}

impl StepTimes {
    pub fn total_ms(&self) -> f64 {
        self.accumulate_ms + self.validate_ms + self.compensate_ms
    }
}

/// The refined cloud and what each step did.
#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    pub cloud: HyperCloud,
    pub validate: Option<ValidateStats>,
    pub compensate: Option<CompensateStats>,
    pub times: StepTimes,
}

/// Refines the radar of one frame.
pub fn refine(frame: &Frame, cfg: &RefineConfig) -> Refined {
    let t0 = Instant::now();
    let mut cloud = accumulate(frame, cfg.window_s, cfg.sensor_velocity);
    if !cfg.accumulate {
        cloud = newest_sweeps(&cloud);
    }
    let t1 = Instant::now();
    let mut vstats = None;
    if cfg.validation {
        let (keep, s) = validate(&cloud, &cfg.validate);
        cloud = cloud.filtered(&keep);
        vstats = Some(s);
    }
    let t2 = Instant::now();
    let mut cstats = None;
    if cfg.compensation {
        cstats = Some(compensate(&mut cloud, &cfg.compensate).0);
    }
    let t3 = Instant::now();
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    Refined {
        cloud,
        validate: vstats,
        compensate: cstats,
        times: StepTimes {
            accumulate_ms: ms(t0, t1),
            validate_ms: ms(t1, t2),
            compensate_ms: ms(t2, t3),
        },
    }
}

/// Keeps each channel's sweep closest to the keyframe.
fn newest_sweeps(cloud: &HyperCloud) -> HyperCloud {
    let mut best: Vec<Option<u32>> = vec![None; cloud.channels.len()];
    for (i, s) in cloud.sweeps.iter().enumerate() {
        let b = &mut best[s.channel as usize];
        if b.is_none_or(|j| s.dt.abs() < cloud.sweeps[j as usize].dt.abs()) {
            *b = Some(i as u32);
        }
    }
    let keep: Vec<bool> = cloud
        .points
        .iter()
        .map(|p| best[cloud.sweeps[p.sweep as usize].channel as usize] == Some(p.sweep))
        .collect();
    cloud.filtered(&keep)
}
