//! What to simulate: the preset (scene count and length, world mix, sensor models), its two
//! built-in values `smoke` and `mini`, and its validation.
//!
//! Every struct is `deny_unknown_fields` with defaults, so a custom preset (read from TOML by
//! `hyperdet synth --preset FILE.toml`) names only the keys it changes and starts from `mini`.
//! [`Preset::validate`] names the offending key in its error.

use crate::pcd::DataEncoding;
use serde::{Deserialize, Serialize};

/// A configuration error, naming the key (dotted path) at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("preset key `{key}`: {reason}")]
pub struct PresetError {
    pub key: String,
    pub reason: String,
}

/// The whole simulation configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Preset {
    /// A label for logs and the summary.
    pub name: String,
    /// Master seed: the world of scene `i` depends only on `(seed, i)` and the preset.
    pub seed: u64,
    /// Number of scenes.
    pub scenes: usize,
    /// Keyframes per scene (TruckScenes: 40 at 2 Hz = 20 s).
    pub keyframes: usize,
    /// Keyframe rate, Hz (TruckScenes: 2).
    pub keyframe_hz: f64,
    /// Sensor data before the first keyframe, seconds, so that the first keyframe has a full
    /// radar accumulation window (paper Sec. 3.3: 0.5 s).
    pub lead_in_s: f64,
    /// Version directory name (`v<major>.<minor>-(mini|trainval|test)`); `v1.2-mini` is what
    /// the official devkit's auto-detection picks first.
    pub version: String,
    /// Share of scenes in the `val` split of `splits.json` (the rest is `train`).
    pub val_fraction: f64,
    pub world: WorldConfig,
    pub ego: EgoConfig,
    pub radar: RadarConfig,
    pub lidar: LidarConfig,
    /// The on-disk format the world is written in (the writer); [`Preset::for_format`] also
    /// puts that dataset's sensor rig on the ego.
    pub format: OutputFormat,
    /// What only the OmniHD-Scenes writer uses (radar fields the TruckScenes format lacks).
    pub omnihd: OmniHdConfig,
}

/// The on-disk format of the written world.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OutputFormat {
    /// MAN TruckScenes (PCD point files, `v1.x-*` tables; FORMATS.md section 1).
    #[default]
    Truckscenes,
    /// OmniHD-Scenes (`.bin` point files per clip, `v1.0-*` tables; docs/omnihd.md).
    Omnihd,
}

impl OutputFormat {
    /// Names accepted by [`std::str::FromStr`].
    pub const NAMES: [&'static str; 2] = ["truckscenes", "omnihd"];

    pub fn name(self) -> &'static str {
        match self {
            OutputFormat::Truckscenes => "truckscenes",
            OutputFormat::Omnihd => "omnihd",
        }
    }
}

impl std::str::FromStr for OutputFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "truckscenes" => Ok(OutputFormat::Truckscenes),
            "omnihd" => Ok(OutputFormat::Omnihd),
            _ => Err(format!(
                "unknown format {s:?} (expected one of: {})",
                OutputFormat::NAMES.join(", ")
            )),
        }
    }
}

/// The OmniHD radar record's fields that the TruckScenes format has no slot for
/// (`synth/omnihd_writer.rs`, docs/omnihd.md "Synthetic OmniHD world").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OmniHdConfig {
    /// Share of the written radar points marked `valid_flag = 0`, each point independently.
    pub invalid_fraction: f64,
    /// Receiver noise floor, dB: `power = SNR_measured + noise_floor_db`, where
    /// `SNR_measured` is the radar equation on the written (measured) RCS, range and azimuth.
    pub noise_floor_db: f64,
    /// `motion_state = 1` when the Doppler differs from the static-world expectation
    /// `-u . v_sensor` by more than this, m/s.
    pub motion_threshold_mps: f64,
}

impl Default for OmniHdConfig {
    fn default() -> Self {
        Self {
            invalid_fraction: 0.03,
            noise_floor_db: 40.0,
            motion_threshold_mps: 0.5,
        }
    }
}

/// Road layouts, structures and traffic.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Relative frequency of each area type (TruckScenes is mostly highway).
    pub area_weights: AreaWeights,
    /// Multiplier on each area's traffic density (vehicles per km per lane) and pedestrians.
    pub traffic_density: f64,
    /// Multiplier on the density of background structures (guard rails stay continuous;
    /// poles, signs, vegetation, buildings and containers scale).
    pub structure_density: f64,
    /// Whether agents (everything annotated except the ego trailer) are placed.
    pub agents: bool,
    /// Whether background structures are placed.
    pub structures: bool,
    /// Largest ground grade (rise over run) of a scene's ground plane.
    pub max_grade: f64,
    /// Amplitude of the ground roughness, metres.
    pub roughness_m: f64,
    /// Largest road curvature magnitude, 1/m (0 = straight roads).
    pub max_curvature: f64,
    /// Objects are annotated at a keyframe when their centre lies within this BEV distance of
    /// the ego and at least one LiDAR point or radar return falls in their box.
    pub annotation_range_m: f64,
}

/// Relative weights of the four area types.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AreaWeights {
    pub highway: f64,
    pub rural: f64,
    pub city: f64,
    pub terminal: f64,
}

/// The ego truck.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EgoConfig {
    /// Multiplier on the area's typical ego speed (0 = the ego stands still).
    pub speed_scale: f64,
    /// Amplitude of the ego's speed changes, m/s.
    pub speed_variation_mps: f64,
    /// Whether the tractor pulls a trailer (annotated as `vehicle.ego_trailer`).
    pub trailer: bool,
    /// Length of the ego rig, metres: traffic keeps this much of the ego's lane clear (20 for
    /// the tractor and trailer, 4.9 for OmniHD's passenger car).
    pub length_m: f64,
}

/// Where a sensor sits on the tractor: ego body frame (x forward, y left, z up; origin at the
/// rear axle on the ground), yaw about z in degrees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadarMount {
    pub channel: String,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw_deg: f64,
    /// Rear-looking radars have the wider azimuth field of view.
    #[serde(default)]
    pub rear: bool,
    /// Offset of this radar's 20 Hz cycle, milliseconds (the radars are not synchronised).
    #[serde(default)]
    pub phase_ms: f64,
}

/// The six-radar model (Continental ARS 548-like).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RadarConfig {
    pub rate_hz: f64,
    pub sensors: Vec<RadarMount>,
    /// Azimuth field of view of the front and side radars, degrees (full width).
    pub fov_azimuth_deg: f64,
    /// Azimuth field of view of the rear radars, degrees.
    pub fov_azimuth_rear_deg: f64,
    /// Elevation field of view, degrees (full width).
    pub fov_elevation_deg: f64,
    pub max_range_m: f64,
    pub min_range_m: f64,
    /// At most this many detections per sweep (strongest kept).
    pub max_detections: usize,
    /// Lumped radar-equation constant: `SNR_dB = RCS_dBsm + sensitivity_db - 40 log10(r)`
    /// relative to the detection threshold; a Swerling-I target is then detected with
    /// probability `exp(-1 / SNR)`.
    pub sensitivity_db: f64,
    /// Antenna gain loss at the edge of the azimuth field of view, dB (two-way), quadratic in
    /// the off-boresight angle.
    pub edge_loss_db: f64,
    /// Multiplier on every object's and structure's scattering-centre density.
    pub scatter_scale: f64,
    /// Share of the scattering-centre density that is diffuse: drawn afresh at random places
    /// on the visible faces in every sweep. The rest are persistent dominant scatterers
    /// (corners, edges, facets), fixed in the solid's own frame, that repeat from sweep to
    /// sweep and from radar to radar (`radar.rs`). In `[0, 1]`.
    pub diffuse_fraction: f64,
    /// Per-sweep wander of a persistent scatterer's phase centre over its facet, metres
    /// (standard deviation per axis, before the measurement noise).
    pub scatter_jitter_m: f64,
    /// Measurement noise (standard deviations).
    pub range_std_m: f64,
    pub azimuth_std_deg: f64,
    /// Elevation is much worse than azimuth on automotive radars.
    pub elevation_std_deg: f64,
    pub doppler_std_mps: f64,
    pub rcs_std_db: f64,
    /// Mean false alarms per sweep (uniform in the field of view, random Doppler).
    pub false_alarms_per_sweep: f64,
    /// Mean ground-clutter candidates per sweep (road surface, kerbs; weak, mostly near).
    pub ground_clutter_per_sweep: f64,
    /// Mean RCS of one ground-clutter candidate, dBsm.
    pub ground_clutter_rcs_dbsm: f64,
    /// Probability that a moving object's detection also produces a multipath ghost mirrored
    /// across a guard rail or wall (before the ghost's own detection test).
    pub ghost_probability: f64,
    /// Extra two-way loss of the mirrored path, dB.
    pub ghost_loss_db: f64,
    pub encoding: PcdEncoding,
}

/// One LiDAR.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarMount {
    pub channel: String,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw_deg: f64,
    /// Vertical channels, spread evenly over `[elevation_min_deg, elevation_max_deg]`.
    pub beams: usize,
    /// Azimuth steps over `azimuth_fov_deg`.
    pub columns: usize,
    pub elevation_min_deg: f64,
    pub elevation_max_deg: f64,
    /// Horizontal field of view centred on the mount's yaw, degrees.
    pub azimuth_fov_deg: f64,
    pub max_range_m: f64,
    #[serde(default)]
    pub phase_ms: f64,
}

/// The LiDAR model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    pub rate_hz: f64,
    /// Whether the intermediate (non-keyframe) sweeps are written (at `rate_hz`); without them
    /// only the keyframe LiDAR exists (what the pipeline reads), at a fifth of the disk.
    pub sweeps: bool,
    pub sensors: Vec<LidarMount>,
    pub range_std_m: f64,
    /// Probability that a return is lost regardless of the target.
    pub dropout: f64,
    pub encoding: PcdEncoding,
}

/// PCD `DATA` encoding of the written files.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PcdEncoding {
    Ascii,
    Binary,
    BinaryCompressed,
}

impl From<PcdEncoding> for DataEncoding {
    fn from(e: PcdEncoding) -> Self {
        match e {
            PcdEncoding::Ascii => DataEncoding::Ascii,
            PcdEncoding::Binary => DataEncoding::Binary,
            PcdEncoding::BinaryCompressed => DataEncoding::BinaryCompressed,
        }
    }
}

impl Default for AreaWeights {
    fn default() -> Self {
        Self {
            highway: 0.55,
            rural: 0.2,
            city: 0.15,
            terminal: 0.1,
        }
    }
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            area_weights: AreaWeights::default(),
            traffic_density: 1.0,
            structure_density: 1.0,
            agents: true,
            structures: true,
            max_grade: 0.02,
            roughness_m: 0.03,
            max_curvature: 1.0 / 400.0,
            annotation_range_m: 150.0,
        }
    }
}

impl Default for EgoConfig {
    fn default() -> Self {
        Self {
            speed_scale: 1.0,
            speed_variation_mps: 1.5,
            trailer: true,
            length_m: 20.0,
        }
    }
}

/// The six TruckScenes radar channels, mounted left/right x front/side/back on the tractor.
pub fn default_radars() -> Vec<RadarMount> {
    let m = |channel: &str, x, y, z, yaw_deg, rear, phase_ms| RadarMount {
        channel: channel.into(),
        x,
        y,
        z,
        yaw_deg,
        rear,
        phase_ms,
    };
    vec![
        m("RADAR_LEFT_FRONT", 4.55, 1.1, 0.75, 30.0, false, 0.0),
        m("RADAR_LEFT_SIDE", 3.2, 1.3, 0.9, 90.0, false, 8.0),
        m("RADAR_LEFT_BACK", -1.0, 1.38, 0.9, 150.0, true, 17.0),
        m("RADAR_RIGHT_FRONT", 4.55, -1.1, 0.75, -30.0, false, 29.0),
        m("RADAR_RIGHT_SIDE", 3.2, -1.3, 0.9, -90.0, false, 36.0),
        m("RADAR_RIGHT_BACK", -1.0, -1.38, 0.9, -150.0, true, 44.0),
    ]
}

/// The six TruckScenes LiDAR channels: two long-range (64 beams, +-11.25 deg) at the cabin's
/// front corners, four short-range wide-angle ones (+-45 deg) on the cabin. `long_columns` and
/// `short_columns` set the density; `beams` the vertical channels of every unit.
pub fn default_lidars(beams: usize, long_columns: usize, short_columns: usize) -> Vec<LidarMount> {
    let long = |channel: &str, y: f64, yaw: f64| LidarMount {
        channel: channel.into(),
        x: 4.4,
        y,
        z: 2.9,
        yaw_deg: yaw,
        beams,
        columns: long_columns,
        elevation_min_deg: -11.25,
        elevation_max_deg: 11.25,
        azimuth_fov_deg: 230.0,
        max_range_m: 200.0,
        phase_ms: 0.0,
    };
    let short = |channel: &str, x: f64, y: f64, z: f64, yaw: f64| LidarMount {
        channel: channel.into(),
        x,
        y,
        z,
        yaw_deg: yaw,
        beams,
        columns: short_columns,
        elevation_min_deg: -45.0,
        elevation_max_deg: 45.0,
        azimuth_fov_deg: 180.0,
        max_range_m: 60.0,
        phase_ms: 0.0,
    };
    vec![
        long("LIDAR_LEFT", 1.25, 55.0),
        long("LIDAR_RIGHT", -1.25, -55.0),
        short("LIDAR_TOP_FRONT", 4.6, 0.0, 3.7, 0.0),
        short("LIDAR_TOP_LEFT", 3.0, 1.2, 3.95, 90.0),
        short("LIDAR_TOP_RIGHT", 3.0, -1.2, 3.95, -90.0),
        short("LIDAR_REAR", 2.2, 0.0, 4.3, 180.0),
    ]
}

/// OmniHD-Scenes' six radar positions on a passenger car (ego origin under the rear axle; the
/// body spans x in [-1.0, 3.9] m, y in [-0.93, 0.93] m), in the devkit's order. Our own
/// numbers: the devkit publishes no calibration. All six at one rate, each a few milliseconds
/// before the LiDAR (phases 93 .. 78 ms of a 100 ms cycle), so that every sync record holds one
/// reading of each.
pub fn omnihd_radars() -> Vec<RadarMount> {
    let m = |channel: &str, x, y, yaw_deg, rear, phase_ms| RadarMount {
        channel: channel.into(),
        x,
        y,
        z: 0.55,
        yaw_deg,
        rear,
        phase_ms,
    };
    vec![
        m("radar_front", 3.85, 0.0, 0.0, false, 93.0),
        m("radar_left_front", 3.55, 0.8, 45.0, false, 90.0),
        m("radar_right_front", 3.55, -0.8, -45.0, false, 87.0),
        m("radar_back", -0.95, 0.0, 180.0, true, 84.0),
        m("radar_left_back", -0.7, 0.85, 135.0, true, 81.0),
        m("radar_right_back", -0.7, -0.85, -135.0, true, 78.0),
    ]
}

/// OmniHD-Scenes' top LiDAR (`lidar_top_compensation`), on the roof: 360 degrees, -25 .. +15
/// degrees of elevation, `beams` x `columns` rays.
pub fn omnihd_lidar(beams: usize, columns: usize) -> LidarMount {
    LidarMount {
        channel: crate::omnihd::LIDAR_CHANNEL.into(),
        x: 1.3,
        y: 0.0,
        z: 1.9,
        yaw_deg: 0.0,
        beams,
        columns,
        elevation_min_deg: -25.0,
        elevation_max_deg: 15.0,
        azimuth_fov_deg: 360.0,
        max_range_m: 200.0,
        phase_ms: 0.0,
    }
}

impl Default for RadarConfig {
    fn default() -> Self {
        Self {
            rate_hz: 20.0,
            sensors: default_radars(),
            fov_azimuth_deg: 120.0,
            fov_azimuth_rear_deg: 120.0,
            fov_elevation_deg: 28.0,
            max_range_m: 190.0,
            min_range_m: 0.5,
            max_detections: 800,
            sensitivity_db: 93.0,
            edge_loss_db: 4.0,
            scatter_scale: 1.0,
            diffuse_fraction: 0.3,
            scatter_jitter_m: 0.05,
            range_std_m: 0.15,
            azimuth_std_deg: 0.3,
            elevation_std_deg: 1.0,
            doppler_std_mps: 0.1,
            rcs_std_db: 1.5,
            false_alarms_per_sweep: 8.0,
            ground_clutter_per_sweep: 60.0,
            ground_clutter_rcs_dbsm: -14.0,
            ghost_probability: 0.4,
            ghost_loss_db: 6.0,
            encoding: PcdEncoding::Binary,
        }
    }
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self {
            rate_hz: 10.0,
            sweeps: false,
            sensors: default_lidars(64, 1800, 512),
            range_std_m: 0.02,
            dropout: 0.02,
            encoding: PcdEncoding::BinaryCompressed,
        }
    }
}

impl Default for Preset {
    fn default() -> Self {
        Self::mini()
    }
}

impl Preset {
    /// About the size of TruckScenes v1.2-mini: 10 scenes x 40 keyframes (20 s), six radars at
    /// 20 Hz, six 64-beam LiDARs at the real density (~240k points per keyframe), keyframe
    /// LiDAR only.
    pub fn mini() -> Self {
        Self {
            name: "mini".into(),
            seed: 0,
            scenes: 10,
            keyframes: 40,
            keyframe_hz: 2.0,
            lead_in_s: 0.5,
            version: "v1.2-mini".into(),
            val_fraction: 0.2,
            world: WorldConfig::default(),
            ego: EgoConfig::default(),
            radar: RadarConfig::default(),
            lidar: LidarConfig::default(),
            format: OutputFormat::Truckscenes,
            omnihd: OmniHdConfig::default(),
        }
    }

    /// This preset written in `format`, with that dataset's rig. TruckScenes: unchanged.
    /// OmniHD-Scenes: a passenger car (no trailer, [`EgoConfig::length_m`] 4.9 m), the six
    /// radars of [`omnihd_radars`] at the LiDAR's rate, one top LiDAR ([`omnihd_lidar`]) with
    /// the beams and columns of this preset's first LiDAR, version `v1.0-trainval`, 30 % of the
    /// scenes in `val` (the paper's 70/30 split). The world (areas, traffic, structures, radar
    /// physics) is the same.
    /// A preset that already carries an OmniHD rig (its radars all OmniHD channels, its one
    /// LiDAR `lidar_top_compensation`) keeps it.
    pub fn for_format(mut self, format: OutputFormat) -> Self {
        let omnihd_rig = self
            .radar
            .sensors
            .iter()
            .all(|s| crate::omnihd::RADAR_CHANNELS.contains(&s.channel.as_str()))
            && self.lidar.sensors.len() == 1
            && self.lidar.sensors[0].channel == crate::omnihd::LIDAR_CHANNEL;
        if format == OutputFormat::Omnihd && !omnihd_rig {
            let (beams, columns) = self
                .lidar
                .sensors
                .first()
                .map_or((64, 1800), |m| (m.beams, m.columns));
            self.name = format!("{}-omnihd", self.name);
            self.version = "v1.0-trainval".into();
            self.val_fraction = 0.3;
            self.ego.trailer = false;
            self.ego.length_m = 4.9;
            self.radar.sensors = omnihd_radars();
            self.radar.rate_hz = self.lidar.rate_hz;
            self.lidar.sensors = vec![omnihd_lidar(beams, columns)];
        }
        self.format = format;
        self
    }

    /// The LiDAR whose keyframe readings define the samples: `LIDAR_LEFT` (TruckScenes),
    /// `lidar_top_compensation` (OmniHD-Scenes).
    pub fn reference_channel(&self) -> &'static str {
        match self.format {
            OutputFormat::Truckscenes => crate::truckscenes::REFERENCE_CHANNEL,
            OutputFormat::Omnihd => crate::omnihd::LIDAR_CHANNEL,
        }
    }

    /// A few short scenes with thin LiDAR (16 beams) at 10 Hz, sweeps included: seconds to
    /// generate, small enough for CI.
    pub fn smoke() -> Self {
        Self {
            name: "smoke".into(),
            scenes: 2,
            keyframes: 6,
            lidar: LidarConfig {
                sweeps: true,
                sensors: default_lidars(16, 512, 128),
                ..LidarConfig::default()
            },
            ..Self::mini()
        }
    }

    /// A built-in preset by name.
    pub fn builtin(name: &str) -> Option<Self> {
        match name {
            "mini" => Some(Self::mini()),
            "smoke" => Some(Self::smoke()),
            _ => None,
        }
    }

    /// Names of the built-in presets.
    pub const BUILTIN: [&'static str; 2] = ["smoke", "mini"];

    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), PresetError> {
        self.validate_run()?;
        self.validate_world()?;
        self.validate_radar()?;
        self.validate_lidar()?;
        self.validate_format()
    }

    /// What the output format can hold: OmniHD-Scenes has the six radar channels of
    /// [`crate::omnihd::RADAR_CHANNELS`], one LiDAR (`lidar_top_compensation`, ego frame), and
    /// one reading of each sensor per sync record (so the radars run at the LiDAR's rate).
    fn validate_format(&self) -> Result<(), PresetError> {
        if self.format != OutputFormat::Omnihd {
            return Ok(());
        }
        for (i, s) in self.radar.sensors.iter().enumerate() {
            if !crate::omnihd::RADAR_CHANNELS.contains(&s.channel.as_str()) {
                return err(
                    &format!("radar.sensors[{i}].channel"),
                    format!(
                        "{:?} is not an OmniHD radar channel ({})",
                        s.channel,
                        crate::omnihd::RADAR_CHANNELS.join(", ")
                    ),
                );
            }
        }
        if self.lidar.sensors.len() != 1 {
            return err(
                "lidar.sensors",
                format!(
                    "the OmniHD format holds one LiDAR ({}), got {}",
                    crate::omnihd::LIDAR_CHANNEL,
                    self.lidar.sensors.len()
                ),
            );
        }
        if self.radar.rate_hz != self.lidar.rate_hz {
            return err(
                "radar.rate_hz",
                format!(
                    "must equal lidar.rate_hz ({}) in the OmniHD format (one reading of each \
                     sensor per sync record), got {}",
                    self.lidar.rate_hz, self.radar.rate_hz
                ),
            );
        }
        let o = &self.omnihd;
        unit("omnihd.invalid_fraction", o.invalid_fraction)?;
        if !o.noise_floor_db.is_finite() {
            return err("omnihd.noise_floor_db", "must be finite".into());
        }
        nonneg("omnihd.motion_threshold_mps", o.motion_threshold_mps)?;
        Ok(())
    }

    /// The dataset's extent: scenes, keyframes and their rate, version, split.
    fn validate_run(&self) -> Result<(), PresetError> {
        if self.scenes == 0 || self.scenes > 100_000 {
            return err(
                "scenes",
                format!("must be in 1..=100000, got {}", self.scenes),
            );
        }
        if self.keyframes == 0 || self.keyframes > 10_000 {
            return err(
                "keyframes",
                format!("must be in 1..=10000, got {}", self.keyframes),
            );
        }
        pos("keyframe_hz", self.keyframe_hz)?;
        if self.keyframe_hz > 20.0 {
            return err(
                "keyframe_hz",
                format!("must be at most 20, got {}", self.keyframe_hz),
            );
        }
        nonneg("lead_in_s", self.lead_in_s)?;
        if self.lead_in_s > 10.0 {
            return err(
                "lead_in_s",
                format!("must be at most 10 s, got {}", self.lead_in_s),
            );
        }
        if crate::truckscenes::db::parse_version_dir(&self.version).is_none() {
            return err(
                "version",
                format!(
                    "{:?} is not a version directory name v<major>.<minor>-(mini|trainval|test)",
                    self.version
                ),
            );
        }
        unit("val_fraction", self.val_fraction)?;
        Ok(())
    }

    /// The world (areas, densities, road and ground) and the ego's speed.
    fn validate_world(&self) -> Result<(), PresetError> {
        let w = &self.world;
        let a = &w.area_weights;
        for (k, v) in [
            ("world.area_weights.highway", a.highway),
            ("world.area_weights.rural", a.rural),
            ("world.area_weights.city", a.city),
            ("world.area_weights.terminal", a.terminal),
        ] {
            nonneg(k, v)?;
        }
        if a.highway + a.rural + a.city + a.terminal <= 0.0 {
            return err(
                "world.area_weights",
                "at least one area weight must be positive".into(),
            );
        }
        nonneg("world.traffic_density", w.traffic_density)?;
        nonneg("world.structure_density", w.structure_density)?;
        if !(w.max_grade.is_finite() && (0.0..=0.2).contains(&w.max_grade)) {
            return err(
                "world.max_grade",
                format!("must lie in [0, 0.2], got {}", w.max_grade),
            );
        }
        if !(w.roughness_m.is_finite() && (0.0..=0.5).contains(&w.roughness_m)) {
            return err(
                "world.roughness_m",
                format!("must lie in [0, 0.5] m, got {}", w.roughness_m),
            );
        }
        if !(w.max_curvature.is_finite() && (0.0..=0.05).contains(&w.max_curvature)) {
            return err(
                "world.max_curvature",
                format!("must lie in [0, 0.05] 1/m, got {}", w.max_curvature),
            );
        }
        pos("world.annotation_range_m", w.annotation_range_m)?;

        nonneg("ego.speed_scale", self.ego.speed_scale)?;
        if self.ego.speed_scale > 3.0 {
            return err(
                "ego.speed_scale",
                format!("must be at most 3, got {}", self.ego.speed_scale),
            );
        }
        nonneg("ego.speed_variation_mps", self.ego.speed_variation_mps)?;
        if !(self.ego.length_m.is_finite() && (1.0..=40.0).contains(&self.ego.length_m)) {
            return err(
                "ego.length_m",
                format!("must lie in [1, 40] m, got {}", self.ego.length_m),
            );
        }
        if self.ego.speed_variation_mps > 10.0 {
            return err(
                "ego.speed_variation_mps",
                format!("must be at most 10, got {}", self.ego.speed_variation_mps),
            );
        }
        Ok(())
    }

    /// The radars: rate, mounts and phases, field of view, detection and noise model.
    fn validate_radar(&self) -> Result<(), PresetError> {
        let r = &self.radar;
        pos("radar.rate_hz", r.rate_hz)?;
        if r.rate_hz > 100.0 {
            return err(
                "radar.rate_hz",
                format!("must be at most 100, got {}", r.rate_hz),
            );
        }
        if r.rate_hz < self.keyframe_hz {
            return err(
                "radar.rate_hz",
                format!(
                    "must be at least keyframe_hz ({}), got {}",
                    self.keyframe_hz, r.rate_hz
                ),
            );
        }
        let period_ms = 1000.0 / r.rate_hz;
        check_channels(
            "radar.sensors",
            r.sensors.iter().map(|s| s.channel.as_str()),
        )?;
        for (i, s) in r.sensors.iter().enumerate() {
            for (k, v) in [("x", s.x), ("y", s.y), ("z", s.z), ("yaw_deg", s.yaw_deg)] {
                if !v.is_finite() {
                    return err(
                        &format!("radar.sensors[{i}].{k}"),
                        format!("must be finite, got {v}"),
                    );
                }
            }
            if !(s.phase_ms.is_finite() && s.phase_ms >= 0.0 && s.phase_ms < period_ms) {
                return err(
                    &format!("radar.sensors[{i}].phase_ms"),
                    format!("must lie in [0, {period_ms}) ms, got {}", s.phase_ms),
                );
            }
        }
        for (k, v) in [
            ("radar.fov_azimuth_deg", r.fov_azimuth_deg),
            ("radar.fov_azimuth_rear_deg", r.fov_azimuth_rear_deg),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 360.0) {
                return err(k, format!("must lie in (0, 360] degrees, got {v}"));
            }
        }
        if !(r.fov_elevation_deg.is_finite()
            && r.fov_elevation_deg > 0.0
            && r.fov_elevation_deg < 180.0)
        {
            return err(
                "radar.fov_elevation_deg",
                format!("must lie in (0, 180) degrees, got {}", r.fov_elevation_deg),
            );
        }
        pos("radar.max_range_m", r.max_range_m)?;
        nonneg("radar.min_range_m", r.min_range_m)?;
        if r.min_range_m >= r.max_range_m {
            return err(
                "radar.min_range_m",
                format!(
                    "must be below radar.max_range_m ({}), got {}",
                    r.max_range_m, r.min_range_m
                ),
            );
        }
        if r.max_detections == 0 || r.max_detections > 100_000 {
            return err(
                "radar.max_detections",
                format!("must be in 1..=100000, got {}", r.max_detections),
            );
        }
        if !r.sensitivity_db.is_finite() {
            return err("radar.sensitivity_db", "must be finite".into());
        }
        nonneg("radar.edge_loss_db", r.edge_loss_db)?;
        nonneg("radar.scatter_scale", r.scatter_scale)?;
        nonneg("radar.scatter_jitter_m", r.scatter_jitter_m)?;
        if !(0.0..=1.0).contains(&r.diffuse_fraction) {
            return err(
                "radar.diffuse_fraction",
                format!("must be in [0, 1], got {}", r.diffuse_fraction),
            );
        }
        for (k, v) in [
            ("radar.range_std_m", r.range_std_m),
            ("radar.azimuth_std_deg", r.azimuth_std_deg),
            ("radar.elevation_std_deg", r.elevation_std_deg),
            ("radar.doppler_std_mps", r.doppler_std_mps),
            ("radar.rcs_std_db", r.rcs_std_db),
            ("radar.false_alarms_per_sweep", r.false_alarms_per_sweep),
            ("radar.ground_clutter_per_sweep", r.ground_clutter_per_sweep),
            ("radar.ghost_loss_db", r.ghost_loss_db),
        ] {
            nonneg(k, v)?;
        }
        if r.false_alarms_per_sweep > 10_000.0 || r.ground_clutter_per_sweep > 10_000.0 {
            return err(
                "radar.false_alarms_per_sweep",
                "false alarms and ground clutter must each be at most 10000 per sweep".into(),
            );
        }
        if !r.ground_clutter_rcs_dbsm.is_finite() {
            return err("radar.ground_clutter_rcs_dbsm", "must be finite".into());
        }
        unit("radar.ghost_probability", r.ghost_probability)?;
        Ok(())
    }

    /// The LiDARs: rate, mounts (the reference channel among them), beams and columns.
    fn validate_lidar(&self) -> Result<(), PresetError> {
        let l = &self.lidar;
        pos("lidar.rate_hz", l.rate_hz)?;
        if l.rate_hz > 100.0 || l.rate_hz < self.keyframe_hz {
            return err(
                "lidar.rate_hz",
                format!("must lie in [keyframe_hz, 100], got {}", l.rate_hz),
            );
        }
        let lperiod_ms = 1000.0 / l.rate_hz;
        check_channels(
            "lidar.sensors",
            l.sensors.iter().map(|s| s.channel.as_str()),
        )?;
        if !l.sensors.is_empty()
            && !l
                .sensors
                .iter()
                .any(|s| s.channel == self.reference_channel())
        {
            return err(
                "lidar.sensors",
                format!(
                    "must include the reference channel {} (evaluation distances are measured from its keyframe)",
                    self.reference_channel()
                ),
            );
        }
        for (i, s) in l.sensors.iter().enumerate() {
            let key = |k: &str| format!("lidar.sensors[{i}].{k}");
            for (k, v) in [("x", s.x), ("y", s.y), ("z", s.z), ("yaw_deg", s.yaw_deg)] {
                if !v.is_finite() {
                    return err(&key(k), format!("must be finite, got {v}"));
                }
            }
            if s.beams == 0 || s.beams > 1024 {
                return err(
                    &key("beams"),
                    format!("must be in 1..=1024, got {}", s.beams),
                );
            }
            if s.columns == 0 || s.columns > 8192 {
                return err(
                    &key("columns"),
                    format!("must be in 1..=8192, got {}", s.columns),
                );
            }
            if !(s.elevation_min_deg.is_finite()
                && s.elevation_max_deg.is_finite()
                && -90.0 < s.elevation_min_deg
                && s.elevation_min_deg <= s.elevation_max_deg
                && s.elevation_max_deg < 90.0)
            {
                return err(
                    &key("elevation_min_deg"),
                    format!(
                        "need -90 < elevation_min_deg <= elevation_max_deg < 90, got {} and {}",
                        s.elevation_min_deg, s.elevation_max_deg
                    ),
                );
            }
            if !(s.azimuth_fov_deg.is_finite()
                && s.azimuth_fov_deg > 0.0
                && s.azimuth_fov_deg <= 360.0)
            {
                return err(
                    &key("azimuth_fov_deg"),
                    format!("must lie in (0, 360], got {}", s.azimuth_fov_deg),
                );
            }
            pos(&key("max_range_m"), s.max_range_m)?;
            if !(s.phase_ms.is_finite() && s.phase_ms >= 0.0 && s.phase_ms < lperiod_ms) {
                return err(
                    &key("phase_ms"),
                    format!("must lie in [0, {lperiod_ms}) ms, got {}", s.phase_ms),
                );
            }
        }
        nonneg("lidar.range_std_m", l.range_std_m)?;
        unit("lidar.dropout", l.dropout)?;
        if l.sensors.is_empty() {
            return err(
                "lidar.sensors",
                format!(
                    "at least the reference LiDAR ({}) is needed: keyframes are defined by it",
                    self.reference_channel()
                ),
            );
        }
        Ok(())
    }
}

fn err(key: &str, reason: String) -> Result<(), PresetError> {
    Err(PresetError {
        key: key.into(),
        reason,
    })
}

fn pos(key: &str, v: f64) -> Result<(), PresetError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        err(key, format!("must be a positive number, got {v}"))
    }
}

fn nonneg(key: &str, v: f64) -> Result<(), PresetError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        err(key, format!("must be a non-negative number, got {v}"))
    }
}

fn unit(key: &str, v: f64) -> Result<(), PresetError> {
    if v.is_finite() && (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        err(key, format!("must lie in [0, 1], got {v}"))
    }
}

fn check_channels<'a>(key: &str, names: impl Iterator<Item = &'a str>) -> Result<(), PresetError> {
    let mut seen = std::collections::HashSet::new();
    for (i, n) in names.enumerate() {
        if n.is_empty() || !n.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_') {
            return Err(PresetError {
                key: format!("{key}[{i}].channel"),
                reason: format!("{n:?} must be a non-empty name of letters, digits and _"),
            });
        }
        if !seen.insert(n) {
            return Err(PresetError {
                key: format!("{key}[{i}].channel"),
                reason: format!("channel {n} appears twice"),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_validate() {
        for n in Preset::BUILTIN {
            Preset::builtin(n).unwrap().validate().unwrap();
        }
    }

    #[test]
    fn the_omnihd_rig_replaces_the_truck_rig_and_is_checked() {
        for n in Preset::BUILTIN {
            let ts = Preset::builtin(n).unwrap();
            assert_eq!(ts.clone().for_format(OutputFormat::Truckscenes), ts);
            let p = ts.clone().for_format(OutputFormat::Omnihd);
            p.validate().unwrap();
            assert_eq!(p.format, OutputFormat::Omnihd);
            assert_eq!(p.reference_channel(), "lidar_top_compensation");
            let radars: Vec<&str> = p.radar.sensors.iter().map(|s| s.channel.as_str()).collect();
            assert_eq!(radars, crate::omnihd::RADAR_CHANNELS);
            assert_eq!((p.radar.rate_hz, p.lidar.rate_hz), (10.0, 10.0));
            assert_eq!(p.lidar.sensors.len(), 1);
            // The LiDAR density of the preset's first LiDAR; the world and scenes unchanged.
            let (a, b) = (&p.lidar.sensors[0], &ts.lidar.sensors[0]);
            assert_eq!((a.beams, a.columns), (b.beams, b.columns));
            assert_eq!(
                (p.scenes, p.keyframes, &p.world),
                (ts.scenes, ts.keyframes, &ts.world)
            );
            assert!(!p.ego.trailer && p.ego.length_m < 5.0);
            assert_eq!((p.version.as_str(), p.val_fraction), ("v1.0-trainval", 0.3));
            // Applying it twice changes nothing.
            assert_eq!(p.clone().for_format(OutputFormat::Omnihd), p);
        }
        let omni = || Preset::smoke().for_format(OutputFormat::Omnihd);
        let mut p = omni();
        p.radar.rate_hz = 5.0;
        assert_eq!(p.validate().unwrap_err().key, "radar.rate_hz");
        let mut p = omni();
        p.radar.sensors[2].channel = "RADAR_LEFT_SIDE".into();
        assert_eq!(p.validate().unwrap_err().key, "radar.sensors[2].channel");
        let mut p = omni();
        let mut second = p.lidar.sensors[0].clone();
        second.channel = "lidar_front".into();
        p.lidar.sensors.push(second);
        assert_eq!(p.validate().unwrap_err().key, "lidar.sensors");
        let mut p = omni();
        p.omnihd.invalid_fraction = 1.5;
        assert_eq!(p.validate().unwrap_err().key, "omnihd.invalid_fraction");
        // The TruckScenes rig under the OmniHD format lacks its reference LiDAR.
        let mut p = Preset::smoke();
        p.format = OutputFormat::Omnihd;
        assert_eq!(p.validate().unwrap_err().key, "lidar.sensors");
        assert_eq!("omnihd".parse::<OutputFormat>(), Ok(OutputFormat::Omnihd));
        assert!(
            "nuscenes"
                .parse::<OutputFormat>()
                .unwrap_err()
                .contains("truckscenes, omnihd")
        );
    }

    #[test]
    fn bad_values_name_their_key() {
        let mut p = Preset::smoke();
        p.radar.fov_azimuth_deg = -3.0;
        assert_eq!(p.validate().unwrap_err().key, "radar.fov_azimuth_deg");
        let mut p = Preset::smoke();
        p.lidar.sensors[2].beams = 0;
        assert_eq!(p.validate().unwrap_err().key, "lidar.sensors[2].beams");
        let mut p = Preset::smoke();
        p.radar.sensors[1].channel = p.radar.sensors[0].channel.clone();
        assert_eq!(p.validate().unwrap_err().key, "radar.sensors[1].channel");
        let mut p = Preset::smoke();
        p.version = "v1.2-foo".into();
        assert_eq!(p.validate().unwrap_err().key, "version");
        let mut p = Preset::smoke();
        p.scenes = 0;
        assert!(p.validate().unwrap_err().to_string().contains("`scenes`"));
    }
}
