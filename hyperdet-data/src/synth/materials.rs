//! How each kind of thing answers the two sensors: LiDAR reflectivity, and for radar the
//! density and strength of its scattering centres.
//!
//! Radar: per sweep, a solid seen from a radar offers on average
//! `per_m2 x (projected visible area) + per_m x (length) + fixed` candidate scattering centres,
//! scaled by the preset's `radar.scatter_scale`: most of them persistent scatterers fixed on the
//! solid (facets, line and edge scatterers, `radar.rs`), the share `radar.diffuse_fraction`
//! drawn afresh each sweep. Each centre has an RCS drawn around `rcs_dbsm` with
//! standard deviation `rcs_spread_db`, and is then detected or not by the radar equation
//! (`radar.rs`). `per_m` is what makes long, thin, corrugated things (guard rails) return along
//! their whole length even at grazing angles, as real ones do.
//!
//! The values were calibrated so that the synthetic `mini` world lands near the real TruckScenes
//! statistics (FORMATS.md section 1, "Measured statistics"; the comparison table is in the
//! README, "The synthetic world").

/// Sensor response of one kind of surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// LiDAR reflectivity in [0, 1] (diffuse).
    pub reflectivity: f32,
    /// Radar scattering centres per square metre of projected visible area per sweep.
    pub per_m2: f64,
    /// Radar scattering centres per metre of the solid's length per sweep.
    pub per_m: f64,
    /// Radar scattering centres per solid per sweep.
    pub fixed: f64,
    /// Mean RCS of one centre, dBsm.
    pub rcs_dbsm: f64,
    /// Spread of a centre's RCS, dB (log-normal).
    pub rcs_spread_db: f64,
    /// A smooth, long surface that mirrors radar (multipath ghosts).
    pub reflector: bool,
    /// Foliage: scatters and attenuates radar but does not block its line of sight (LiDAR
    /// still sees it as a surface).
    pub radar_transparent: bool,
}

const fn m(
    reflectivity: f32,
    per_m2: f64,
    per_m: f64,
    fixed: f64,
    rcs_dbsm: f64,
    rcs_spread_db: f64,
) -> Material {
    Material {
        reflectivity,
        per_m2,
        per_m,
        fixed,
        rcs_dbsm,
        rcs_spread_db,
        reflector: false,
        radar_transparent: false,
    }
}

// Agents (annotated).
pub const CAR: Material = m(0.45, 1.05, 0.0, 0.9, -11.0, 5.0);
pub const TRUCK: Material = m(0.40, 1.5, 0.0, 1.5, -9.0, 5.0);
pub const TRAILER: Material = m(0.40, 1.0, 0.0, 1.0, -9.0, 5.0);
/// The ego's own trailer, seen at grazing angles along its sides by the rear radars: its
/// wheels, underride guards and side profile return along the whole length.
pub const EGO_TRAILER: Material = m(0.40, 0.6, 1.1, 1.0, -7.0, 5.0);
pub const BUS: Material = m(0.40, 0.25, 0.0, 0.5, -10.0, 5.0);
pub const VAN: Material = m(0.45, 1.0, 0.0, 1.0, -10.0, 5.0);
pub const MOTORCYCLE: Material = m(0.35, 1.4, 0.0, 0.9, -12.0, 5.0);
pub const BICYCLE: Material = m(0.30, 4.0, 0.0, 1.0, -8.0, 5.0);
pub const PEDESTRIAN: Material = m(0.25, 1.3, 0.0, 0.0, -16.0, 5.0);
pub const ANIMAL: Material = m(0.20, 1.0, 0.0, 0.0, -14.0, 5.0);
pub const CONE: Material = m(0.60, 0.0, 0.0, 1.0, -16.0, 5.0);
pub const BARRIER: Material = m(0.50, 0.6, 0.0, 0.75, -8.0, 6.0);
/// Plastic bins and trolleys: weak for radar.
pub const PUSHABLE: Material = m(0.30, 0.5, 0.0, 0.3, -15.0, 5.0);
/// Sign plates are retro-reflective for LiDAR and flat metal for radar.
pub const SIGN: Material = m(0.95, 1.5, 0.0, 2.0, -2.0, 7.0);

// Background structures (not annotated).
pub const GUARD_RAIL: Material = Material {
    reflector: true,
    ..m(0.35, 0.0, 3.3, 0.0, -3.0, 6.0)
};
pub const POLE: Material = m(0.35, 0.0, 0.0, 2.5, 4.0, 6.0);
pub const GANTRY: Material = m(0.40, 0.05, 0.2, 0.5, 6.0, 7.0);
pub const TRUNK: Material = m(0.20, 0.0, 0.0, 1.5, -1.0, 6.0);
pub const CROWN: Material = Material {
    radar_transparent: true,
    ..m(0.30, 0.25, 0.0, 0.5, -7.0, 7.0)
};
pub const BUSH: Material = Material {
    radar_transparent: true,
    ..m(0.30, 0.2, 0.0, 0.3, -10.0, 6.0)
};
pub const BUILDING: Material = Material {
    reflector: true,
    ..m(0.30, 0.6, 0.0, 2.0, 5.0, 8.0)
};
pub const CONTAINER: Material = Material {
    reflector: true,
    ..m(0.35, 0.8, 0.0, 2.0, 8.0, 8.0)
};
pub const WALL: Material = Material {
    reflector: true,
    ..m(0.25, 0.05, 0.3, 0.0, 2.0, 7.0)
};
pub const FENCE: Material = m(0.20, 0.0, 0.5, 0.0, -8.0, 6.0);

/// LiDAR reflectivity of the road and the verge.
pub const GROUND_REFLECTIVITY: f32 = 0.15;
