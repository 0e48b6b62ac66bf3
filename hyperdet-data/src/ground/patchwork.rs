//! The Patchwork++ estimator: reflected noise removal, concentric zone binning, per-patch
//! fitting (R-VPF + R-GPF, in parallel), ground likelihood estimation, temporal ground revert
//! and the adaptive thresholds, in the reference's order (`PatchWorkpp::estimateGround`).

use super::params::{GroundError, PatchworkParams, RINGS_OF_INTEREST_MAX, TemporalMode, ZONES};
use super::plane::{Moments, Plane, Pt};
use crate::pcd::{LidarCloud, NonFinite};
use rayon::prelude::*;
use std::f64::consts::PI;

/// The label of one input point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum GroundLabel {
    /// In the reference's nonground cloud: above the ground, vertical structure, reflection
    /// noise (RNR), outside `(min_range, max_range]`, or in a patch too sparse to fit.
    Nonground = 0,
    /// In the reference's ground cloud.
    Ground = 1,
    /// In neither cloud: a non-finite point skipped by [`NonFinite::Drop`], or a point whose
    /// `z` is exactly `f32::MIN_POSITIVE`, the value the reference uses to mark removed noise
    /// (its binning skips every such point).
    Skipped = 2,
}

/// One fitted patch, as the reference's `getCenters()` / `getNormals()` report them, plus where
/// it lies and what became of its ground points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PatchFit {
    pub zone: usize,
    pub ring: usize,
    pub sector: usize,
    /// Ring index counted outwards over all zones.
    pub concentric_idx: usize,
    /// Mean of the final ground points of the patch (`pc_mean_`).
    pub center: [f32; 3],
    /// Unit normal of the final plane, `n_z >= 0` (`normal_`).
    pub normal: [f32; 3],
    /// Smallest eigenvalue of the plane's covariance (the reference's flatness).
    pub flatness: f32,
    /// Whether the patch's plane points ended as ground.
    pub ground: bool,
}

/// The result of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundSegmentation {
    /// One label per input point, in input order.
    pub labels: Vec<GroundLabel>,
    /// Every fitted patch, in the reference's processing order (zone, ring, sector).
    pub patches: Vec<PatchFit>,
}

impl GroundSegmentation {
    /// Indices of the ground points, ascending.
    pub fn ground_indices(&self) -> Vec<usize> {
        self.indices_of(GroundLabel::Ground)
    }

    /// Indices of the nonground points, ascending.
    pub fn nonground_indices(&self) -> Vec<usize> {
        self.indices_of(GroundLabel::Nonground)
    }

    /// Indices with the given label, ascending.
    pub fn indices_of(&self, label: GroundLabel) -> Vec<usize> {
        self.labels
            .iter()
            .enumerate()
            .filter(|(_, l)| **l == label)
            .map(|(i, _)| i)
            .collect()
    }

    /// Number of points with the given label.
    pub fn count(&self, label: GroundLabel) -> usize {
        self.labels.iter().filter(|l| **l == label).count()
    }
}

/// What the reference adapts from frame to frame.
#[derive(Debug, Clone, PartialEq)]
pub struct AdaptiveState {
    /// Sensor height used by RNR and the zone-0 seed margin; after a frame, minus the mean
    /// ground elevation of ring 0.
    pub sensor_height: f64,
    /// Elevation thresholds of the rings of interest.
    pub elevation_thr: [f64; RINGS_OF_INTEREST_MAX],
    /// Flatness thresholds of the rings of interest.
    pub flatness_thr: [f64; RINGS_OF_INTEREST_MAX],
    update_elevation: [Vec<f64>; RINGS_OF_INTEREST_MAX],
    update_flatness: [Vec<f64>; RINGS_OF_INTEREST_MAX],
    /// The plane of the last fitted patch (the reference's `normal_`, `pc_mean_`, ...).
    last_plane: Plane,
    /// Frames estimated since the state was last reset.
    pub frames: u64,
}

impl AdaptiveState {
    fn initial(p: &PatchworkParams) -> Self {
        let arr = |v: &[f64]| std::array::from_fn(|i| v[i]);
        Self {
            sensor_height: p.sensor_height,
            elevation_thr: arr(&p.elevation_thr),
            flatness_thr: arr(&p.flatness_thr),
            update_elevation: Default::default(),
            update_flatness: Default::default(),
            last_plane: Plane::default(),
            frames: 0,
        }
    }
}

/// The concentric zone model's geometry (the reference's constructor).
#[derive(Debug, Clone)]
struct Czm {
    min_ranges: [f64; ZONES],
    ring_sizes: [f64; ZONES],
    sector_sizes: [f64; ZONES],
    rings: [usize; ZONES],
    sectors: [usize; ZONES],
    /// First patch id of each zone; patch ids follow the processing order.
    offsets: [usize; ZONES],
    patches: usize,
}

impl Czm {
    fn new(p: &PatchworkParams) -> Self {
        let (min, max) = (p.min_range, p.max_range);
        let z2 = (7.0 * min + max) / 8.0;
        let z3 = (3.0 * min + max) / 4.0;
        let z4 = (min + max) / 2.0;
        let rings: [usize; ZONES] = std::array::from_fn(|k| p.num_rings_each_zone[k]);
        let sectors: [usize; ZONES] = std::array::from_fn(|k| p.num_sectors_each_zone[k]);
        let ring_sizes = [
            (z2 - min) / rings[0] as f64,
            (z3 - z2) / rings[1] as f64,
            (z4 - z3) / rings[2] as f64,
            (max - z4) / rings[3] as f64,
        ];
        let sector_sizes: [f64; ZONES] = std::array::from_fn(|k| 2.0 * PI / sectors[k] as f64);
        let mut offsets = [0; ZONES];
        let mut n = 0;
        for k in 0..ZONES {
            offsets[k] = n;
            n += rings[k] * sectors[k];
        }
        Self {
            min_ranges: [min, z2, z3, z4],
            ring_sizes,
            sector_sizes,
            rings,
            sectors,
            offsets,
            patches: n,
        }
    }

    /// `pc2czm` for one point: its patch id, or `None` outside `(min_range, max_range]`.
    ///
    /// The reference computes `r = hypot(x, y)` and `theta = atan2(y, x)` (f64, libm). Both
    /// only matter through comparisons with ring and sector edges, so a point far from every
    /// edge takes a cheap path (`sqrt(x^2 + y^2)`, a polynomial arctangent) that gives the
    /// same patch; a point within a margin of an edge (far above the cheap path's error)
    /// takes the reference's exact computation. `tests::fast_binning_is_the_reference_binning` checks
    /// both on random and on-edge points.
    #[inline]
    fn patch_of(&self, x: f32, y: f32, min_range: f64, max_range: f64) -> Option<u32> {
        let (xd, yd) = (x as f64, y as f64);
        let mut r = (xd * xd + yd * yd).sqrt();
        let mut near = (r - min_range).abs() < EDGE_MARGIN || (r - max_range).abs() < EDGE_MARGIN;
        let mut k = 0;
        let mut t = 0.0;
        if !near && r <= max_range && r > min_range {
            k = self.zone_of(r);
            t = (r - self.min_ranges[k]) / self.ring_sizes[k];
            // Distance to the nearest ring edge (t >= 0 here; the cast truncates).
            let f = t - (t as i64) as f64;
            near = f.min(1.0 - f) * self.ring_sizes[k] < EDGE_MARGIN;
        }
        if near {
            r = xd.hypot(yd);
            if r <= max_range && r > min_range {
                k = self.zone_of(r);
                t = (r - self.min_ranges[k]) / self.ring_sizes[k];
            }
        }
        if !(r <= max_range && r > min_range) {
            return None;
        }
        // static_cast<int> truncates; the values are >= 0 here.
        let ring = (t as usize).min(self.rings[k] - 1);
        let sector = self
            .sector_fast(k, xd, yd)
            .unwrap_or_else(|| self.sector_exact(k, xd, yd));
        Some((self.offsets[k] + ring * self.sectors[k] + sector) as u32)
    }

    #[inline]
    fn zone_of(&self, r: f64) -> usize {
        if r < self.min_ranges[1] {
            0
        } else if r < self.min_ranges[2] {
            1
        } else if r < self.min_ranges[3] {
            2
        } else {
            3
        }
    }

    /// The reference's sector: `min(int(theta / sector_size), n - 1)`, theta in [0, 2 pi).
    fn sector_exact(&self, k: usize, x: f64, y: f64) -> usize {
        let a = y.atan2(x);
        let theta = if a >= 0.0 { a } else { a + 2.0 * PI };
        ((theta / self.sector_sizes[k]) as usize).min(self.sectors[k] - 1)
    }

    /// The sector from a polynomial arctangent, or `None` near an edge.
    #[inline]
    fn sector_fast(&self, k: usize, x: f64, y: f64) -> Option<usize> {
        let size = self.sector_sizes[k];
        let s = fast_theta(x, y) / size;
        let i = s as i64; // s >= 0
        let f = s - i as f64;
        (f * size >= ANGLE_MARGIN
            && (1.0 - f) * size >= ANGLE_MARGIN
            && (i as usize) < self.sectors[k])
            .then_some(i as usize)
    }
}

/// Points closer than this (metres) to a ring edge or range limit are binned with libm's
/// `hypot`; `sqrt(x^2 + y^2)` is within a few ulps (~1e-13 m) of it.
const EDGE_MARGIN: f64 = 1e-9;

/// Points closer than this (radians) to a sector edge are binned with libm's `atan2`; the
/// polynomial's error is below 1e-9 (`binning_tests` measures it).
const ANGLE_MARGIN: f64 = 1e-7;

/// The polar angle in [0, 2 pi] to within 1e-8: octant reduction, then
/// `atan(t) = pi/4 + atan((t - 1) / (t + 1))` for `t > tan(pi/8)`, and the odd Taylor series
/// to u^19 for `|u| <= tan(pi/8)` (remainder < u^21 / 21 < 5e-10).
#[inline]
fn fast_theta(x: f64, y: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = if ax < ay { (ax, ay) } else { (ay, ax) };
    let t = lo / hi; // in [0, 1]
    let (u, base) = if t > std::f64::consts::SQRT_2 - 1.0 {
        ((t - 1.0) / (t + 1.0), FRAC_PI_4)
    } else {
        (t, 0.0)
    };
    let u2 = u * u;
    // Horner over 1 - u2/3 + u2^2/5 - ... - u2^9/19.
    const C: [f64; 10] = [
        1.0,
        -1.0 / 3.0,
        1.0 / 5.0,
        -1.0 / 7.0,
        1.0 / 9.0,
        -1.0 / 11.0,
        1.0 / 13.0,
        -1.0 / 15.0,
        1.0 / 17.0,
        -1.0 / 19.0,
    ];
    let mut poly = 0.0;
    for c in C.iter().rev() {
        poly = c + u2 * poly;
    }
    let mut a = base + u * poly; // atan(lo / hi) in [0, pi/4]
    if ax < ay {
        a = FRAC_PI_2 - a;
    }
    if x < 0.0 {
        a = PI - a;
    }
    if y < 0.0 {
        a = 2.0 * PI - a;
    }
    a
}

// Per-point codes of the binning pass (patch ids are below these).
const CODE_OUT: u32 = u32::MAX; // nonground: out of range
const CODE_NOISE: u32 = u32::MAX - 1; // nonground: RNR
const CODE_SKIP: u32 = u32::MAX - 2; // in neither cloud

// Per-point flags of a patch during fitting.
const ACTIVE: u8 = 0;
const VERTICAL: u8 = 1;
const PLANE_GROUND: u8 = 2;
const PLANE_NONGROUND: u8 = 3;

/// TGR constants of the reference (`temporal_ground_revert`).
const TGR_STDEV_FACTOR: f64 = 1.5;
const TGR_MIN_POINTS_FLAT: usize = 1500;
const TGR_MAX_LINE_VARIABLE: f64 = 8.0;

/// Patchwork++ ground segmentation. Feed it the frames of one LiDAR in order (see
/// [`TemporalMode`]).
///
/// Points are in the sensor frame: relative to the LiDAR, z up, the ground near
/// `z = -sensor_height`; the zones are rings around the sensor's vertical axis. For a cloud in
/// another frame (e.g. merged LiDARs in the ego frame, whose origin is on the ground), use
/// [`Patchwork::estimate_from`] with the position of a virtual sensor.
#[derive(Debug, Clone)]
pub struct Patchwork {
    params: PatchworkParams,
    czm: Czm,
    state: AdaptiveState,
    // Reused buffers.
    codes: Vec<u32>,
    buf: Vec<Pt>,
    flags: Vec<u8>,
}

/// Per-patch parameters read by the fitting (copied out so the parallel part borrows nothing).
#[derive(Debug, Clone, Copy)]
struct FitParams {
    num_iter: usize,
    num_lpr: usize,
    th_seeds: f64,
    th_dist: f64,
    th_seeds_v: f64,
    th_dist_v: f64,
    uprightness_thr: f64,
    enable_rvpf: bool,
    /// `adaptive_seed_selection_margin * sensor_height` for this frame.
    margin_z: f64,
}

impl Patchwork {
    /// A fresh estimator; fails on invalid parameters.
    pub fn new(params: PatchworkParams) -> Result<Self, GroundError> {
        params.validate()?;
        Ok(Self {
            czm: Czm::new(&params),
            state: AdaptiveState::initial(&params),
            params,
            codes: Vec::new(),
            buf: Vec::new(),
            flags: Vec::new(),
        })
    }

    /// The parameters.
    pub fn params(&self) -> &PatchworkParams {
        &self.params
    }

    /// The adaptive state the next frame will start from.
    pub fn state(&self) -> &AdaptiveState {
        &self.state
    }

    /// Back to the initial state, as a fresh estimator.
    pub fn reset(&mut self) {
        self.state = AdaptiveState::initial(&self.params);
    }

    /// Segments a TruckScenes LiDAR sweep (sensor frame).
    pub fn estimate_cloud(
        &mut self,
        cloud: &LidarCloud,
    ) -> Result<GroundSegmentation, GroundError> {
        self.estimate(&cloud.xyz, Some(&cloud.intensity))
    }

    /// Segments a cloud given in another frame, seen from a (virtual) sensor at `sensor`
    /// in that frame (axes parallel; z up): the points are shifted by `-sensor` first.
    pub fn estimate_from(
        &mut self,
        xyz: &[[f32; 3]],
        intensity: Option<&[f32]>,
        sensor: [f32; 3],
    ) -> Result<GroundSegmentation, GroundError> {
        let local: Vec<[f32; 3]> = xyz
            .iter()
            .map(|p| [p[0] - sensor[0], p[1] - sensor[1], p[2] - sensor[2]])
            .collect();
        self.estimate(&local, intensity)
    }

    /// Segments one frame: a label per point of `xyz` (sensor frame). Without `intensity`
    /// reflected noise removal is skipped, as the reference does for a 3-column cloud.
    ///
    /// The steps: RNR and CZM binning (steps 1 and 2 of the reference, [`Patchwork::bin`]),
    /// the points sorted into their patches ([`Patchwork::sort_into_patches`]), the per-patch
    /// fits (step 3, in parallel), ground likelihood estimation and temporal ground revert
    /// ring by ring (step 4, [`ring_by_ring`]), then the adaptive thresholds.
    pub fn estimate(
        &mut self,
        xyz: &[[f32; 3]],
        intensity: Option<&[f32]>,
    ) -> Result<GroundSegmentation, GroundError> {
        let n = xyz.len();
        if n > i32::MAX as usize {
            return Err(GroundError::TooManyPoints {
                points: n,
                max: i32::MAX as usize,
            });
        }
        if let Some(int) = intensity
            && int.len() != n
        {
            return Err(GroundError::Length {
                field: "intensity",
                got: int.len(),
                points: n,
            });
        }
        if self.params.temporal == TemporalMode::PerFrame {
            self.reset();
        }
        let skip_non_finite = self.params.non_finite == NonFinite::Drop;
        if !skip_non_finite {
            check_finite(xyz, intensity)?;
        }
        self.bin(xyz, intensity, skip_non_finite);
        // Labels of the points that never reach a patch.
        let mut labels: Vec<GroundLabel> = self
            .codes
            .iter()
            .map(|&c| {
                if c == CODE_SKIP {
                    GroundLabel::Skipped
                } else {
                    GroundLabel::Nonground
                }
            })
            .collect();
        let offsets = self.sort_into_patches(xyz);

        // 3. Per-patch fitting: independent patches, in parallel; results in patch order.
        let fp = self.fit_params();
        let min_pts = self.params.num_min_pts;
        let mut jobs = patch_slices(&self.czm, &offsets, &mut self.buf, &mut self.flags);
        let last_plane = self.state.last_plane;
        let mut fits: Vec<Option<PatchResult>> = jobs
            .par_iter_mut()
            .with_min_len(4)
            .map(|(zone, pts, flags)| {
                (pts.len() >= min_pts).then(|| fit_patch(*zone, pts, flags, &fp, last_plane))
            })
            .collect();

        let patches = ring_by_ring(
            &self.params,
            &mut self.state,
            &self.czm,
            &fp,
            &mut jobs,
            &mut fits,
            &mut labels,
        );
        update_thresholds(&mut self.state, &self.params);
        self.state.frames += 1;
        Ok(GroundSegmentation { labels, patches })
    }

    /// Steps 1 and 2, RNR and CZM binning, in parallel over chunks of points: each point's
    /// patch id in `self.codes`, or why it has none (`CODE_OUT`, `CODE_NOISE`, `CODE_SKIP`).
    fn bin(&mut self, xyz: &[[f32; 3]], intensity: Option<&[f32]>, skip_non_finite: bool) {
        let n = xyz.len();
        let rnr = if self.params.enable_rnr {
            intensity
        } else {
            None
        };
        let (min_r, max_r) = (self.params.min_range, self.params.max_range);
        let rnr_z = -self.state.sensor_height - self.params.rnr_height_margin;
        let (rnr_angle, rnr_int) = (self.params.rnr_ver_angle_thr, self.params.rnr_intensity_thr);
        let czm = &self.czm;
        self.codes.clear();
        self.codes.resize(n, 0);
        const CHUNK: usize = 8192;
        self.codes
            .par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, codes)| {
                let base = c * CHUNK;
                for (j, code) in codes.iter_mut().enumerate() {
                    let i = base + j;
                    let [x, y, z] = xyz[i];
                    if skip_non_finite
                        && !(x.is_finite()
                            && y.is_finite()
                            && z.is_finite()
                            && intensity.is_none_or(|v| v[i].is_finite()))
                    {
                        *code = CODE_SKIP;
                        continue;
                    }
                    if let Some(int) = rnr {
                        // reflected_noise_removal: r in f32 (sqrt of a float), angle in f64.
                        // The reference tests the angle first; the cheap tests go first here.
                        let zd = z as f64;
                        if zd < rnr_z && (int[i] as f64) < rnr_int {
                            let r = (x * x + y * y).sqrt() as f64;
                            let ver_angle_deg = zd.atan2(r) * 180.0 / PI;
                            if ver_angle_deg < rnr_angle {
                                *code = CODE_NOISE;
                                continue;
                            }
                        }
                    }
                    if z == f32::MIN_POSITIVE {
                        *code = CODE_SKIP;
                        continue;
                    }
                    *code = czm.patch_of(x, y, min_r, max_r).unwrap_or(CODE_OUT);
                }
            });
    }

    /// Counting sort of the binned points into `self.buf`, patch after patch, within a patch
    /// in input order (as the reference appends); every flag `ACTIVE`. Returns the patches'
    /// offsets into the buffer (`patches + 1` of them).
    fn sort_into_patches(&mut self, xyz: &[[f32; 3]]) -> Vec<usize> {
        let np = self.czm.patches;
        let mut offsets = vec![0usize; np + 1];
        for &c in &self.codes {
            if (c as usize) < np {
                offsets[c as usize + 1] += 1;
            }
        }
        for k in 0..np {
            offsets[k + 1] += offsets[k];
        }
        let binned = offsets[np];
        self.buf.clear();
        self.buf.resize(
            binned,
            Pt {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                idx: 0,
            },
        );
        let mut cursor = offsets.clone();
        for (i, &c) in self.codes.iter().enumerate() {
            if (c as usize) < np {
                let [x, y, z] = xyz[i];
                let slot = &mut cursor[c as usize];
                self.buf[*slot] = Pt {
                    x,
                    y,
                    z,
                    idx: i as u32,
                };
                *slot += 1;
            }
        }
        self.flags.clear();
        self.flags.resize(binned, ACTIVE);
        offsets
    }

    /// The fitting's parameters for this frame.
    fn fit_params(&self) -> FitParams {
        FitParams {
            num_iter: self.params.num_iter,
            num_lpr: self.params.num_lpr,
            th_seeds: self.params.th_seeds,
            th_dist: self.params.th_dist,
            th_seeds_v: self.params.th_seeds_v,
            th_dist_v: self.params.th_dist_v,
            uprightness_thr: self.params.uprightness_thr,
            enable_rvpf: self.params.enable_rvpf,
            margin_z: self.params.adaptive_seed_selection_margin * self.state.sensor_height,
        }
    }
}

/// One patch's points and flags, with its zone.
type PatchJob<'a> = (usize, &'a mut [Pt], &'a mut [u8]);

/// The sorted buffer cut into its patches, in patch id order.
fn patch_slices<'a>(
    czm: &Czm,
    offsets: &[usize],
    buf: &'a mut [Pt],
    flags: &'a mut [u8],
) -> Vec<PatchJob<'a>> {
    let mut jobs: Vec<PatchJob<'a>> = Vec::new();
    let mut rest_p: &mut [Pt] = buf;
    let mut rest_f: &mut [u8] = flags;
    for k in 0..ZONES {
        for _ in 0..czm.rings[k] * czm.sectors[k] {
            let id = jobs.len();
            let len = offsets[id + 1] - offsets[id];
            let (p, rp) = rest_p.split_at_mut(len);
            let (f, rf) = rest_f.split_at_mut(len);
            rest_p = rp;
            rest_f = rf;
            jobs.push((k, p, f));
        }
    }
    jobs
}

/// Each point of a patch labelled: ground where its flag is `PLANE_GROUND` and the patch is
/// ground, else nonground.
fn set_labels(labels: &mut [GroundLabel], pts: &[Pt], flags: &[u8], ground: bool) {
    for (pt, &f) in pts.iter().zip(flags) {
        labels[pt.idx as usize] = if f == PLANE_GROUND && ground {
            GroundLabel::Ground
        } else {
            GroundLabel::Nonground
        };
    }
}

/// Step 4, ground likelihood estimation and temporal ground revert, ring by ring: the labels
/// of every fitted patch's points, the adaptive state's samples and plane; the patches' fits.
fn ring_by_ring(
    p: &PatchworkParams,
    st: &mut AdaptiveState,
    czm: &Czm,
    fp: &FitParams,
    jobs: &mut [PatchJob],
    fits: &mut [Option<PatchResult>],
    labels: &mut [GroundLabel],
) -> Vec<PatchFit> {
    let mut patches_out = Vec::new();
    let mut concentric_idx = 0usize;
    let mut ringwise_flatness: Vec<f64> = Vec::new();
    let mut candidates: Vec<Candidate> = Vec::new();
    // The reference's plane state is one member: a fit of an empty set keeps the previous
    // patch's (even the previous frame's) plane. Only a patch whose very first seed set is
    // empty depends on its predecessor; it is refitted here, in order.
    let mut last_plane = st.last_plane;
    for zone in 0..ZONES {
        for ring in 0..czm.rings[zone] {
            for sector in 0..czm.sectors[zone] {
                let id = czm.offsets[zone] + ring * czm.sectors[zone] + sector;
                let Some(fit) = fits[id] else {
                    continue; // too sparse: stays nonground
                };
                let (_, pts, flags) = &mut jobs[id];
                let plane = if fit.stale_start && fit.plane != last_plane {
                    flags.fill(ACTIVE);
                    let refit = fit_patch(zone, pts, flags, fp, last_plane);
                    fits[id] = Some(refit);
                    refit.plane
                } else {
                    fit.plane
                };
                last_plane = plane;
                let (pts, flags): (&[Pt], &[u8]) = (pts, flags);
                let l = Likelihood::of(&plane);
                let fate = l.fate(p, st, concentric_idx, &mut ringwise_flatness);
                let n_ground = flags.iter().filter(|&&f| f == PLANE_GROUND).count();
                match fate {
                    Some(ground) => set_labels(labels, pts, flags, ground),
                    None => {
                        // Its plane-nonground points are nonground now; its plane points wait.
                        set_labels(labels, pts, flags, false);
                        candidates.push(Candidate {
                            patch: patches_out.len(),
                            id,
                            ground_flatness: l.flatness,
                            line_variable: l.line_variable,
                            n_ground,
                        });
                    }
                }
                patches_out.push(PatchFit {
                    zone,
                    ring,
                    sector,
                    concentric_idx,
                    center: plane.mean,
                    normal: plane.normal,
                    flatness: l.flatness32,
                    ground: fate == Some(true) && n_ground > 0,
                });
            }
            if !candidates.is_empty() {
                let (mean, stdev) = if p.enable_tgr {
                    mean_stdev(&ringwise_flatness)
                } else {
                    (0.0, 0.0)
                };
                for c in candidates.drain(..) {
                    let revert = p.enable_tgr
                        && concentric_idx < p.num_rings_of_interest
                        && tgr_reverts(&c, mean, stdev, p.th_dist);
                    if revert {
                        let (_, pts, flags) = &jobs[c.id];
                        set_labels(labels, pts, flags, true);
                        patches_out[c.patch].ground = c.n_ground > 0;
                    }
                }
            }
            // Cleared every ring, as in the reference since its issue #69 fix.
            ringwise_flatness.clear();
            concentric_idx += 1;
        }
    }
    st.last_plane = last_plane;
    patches_out
}

/// What the ground likelihood estimation reads of a patch's plane.
struct Likelihood {
    uprightness: f64,
    elevation: f64,
    flatness32: f32,
    flatness: f64,
    line_variable: f64,
    /// `mean . normal`: negative when the normal points away from the sensor.
    heading: f64,
}

impl Likelihood {
    fn of(plane: &Plane) -> Self {
        let flatness32 = min_coeff(&plane.sv);
        let mut heading = 0.0f64;
        for i in 0..3 {
            heading += (plane.mean[i] * plane.normal[i]) as f64;
        }
        Likelihood {
            uprightness: plane.normal[2] as f64,
            elevation: plane.mean[2] as f64,
            flatness32,
            flatness: flatness32 as f64,
            line_variable: if plane.sv[1] != 0.0 {
                (plane.sv[0] / plane.sv[1]) as f64
            } else {
                f64::MAX
            },
            heading,
        }
    }

    /// The patch's fate: ground (`Some(true)`), nonground (`Some(false)`) or a candidate for
    /// temporal ground revert (`None`). An upright, not elevated patch of the rings of interest
    /// adds its elevation and flatness to the adaptive state's samples and to the ring's.
    fn fate(
        &self,
        p: &PatchworkParams,
        st: &mut AdaptiveState,
        concentric_idx: usize,
        ringwise_flatness: &mut Vec<f64>,
    ) -> Option<bool> {
        let is_upright = self.uprightness > p.uprightness_thr;
        let is_near_zone = concentric_idx < p.num_rings_of_interest;
        let is_heading_outside = self.heading < 0.0;
        let (mut is_not_elevated, mut is_flat) = (false, false);
        if is_near_zone {
            is_not_elevated = self.elevation < st.elevation_thr[concentric_idx];
            is_flat = self.flatness < st.flatness_thr[concentric_idx];
        }
        if is_upright && is_not_elevated && is_near_zone {
            st.update_elevation[concentric_idx].push(self.elevation);
            st.update_flatness[concentric_idx].push(self.flatness);
            ringwise_flatness.push(self.flatness);
        }
        if !is_upright {
            Some(false)
        } else if !is_near_zone {
            Some(true)
        } else if !is_heading_outside {
            Some(false)
        } else if is_not_elevated || is_flat {
            Some(true)
        } else {
            None
        }
    }
}

/// A patch waiting for temporal ground revert.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    /// Index into the frame's [`PatchFit`] list.
    patch: usize,
    /// Patch id.
    id: usize,
    ground_flatness: f64,
    line_variable: f64,
    n_ground: usize,
}

/// `temporal_ground_revert`'s decision for one candidate.
fn tgr_reverts(c: &Candidate, mean: f64, stdev: f64, th_dist: f64) -> bool {
    let mu_flatness = mean + TGR_STDEV_FACTOR * stdev;
    let mut prob_flatness =
        1.0 / (1.0 + ((c.ground_flatness - mu_flatness) / (mu_flatness / 10.0)).exp());
    if c.n_ground > TGR_MIN_POINTS_FLAT && c.ground_flatness < th_dist * th_dist {
        prob_flatness = 1.0;
    }
    let prob_line = if c.line_variable > TGR_MAX_LINE_VARIABLE {
        0.0
    } else {
        1.0
    };
    prob_line * prob_flatness > 0.5
}

/// `calc_mean_stdev`: sample mean and standard deviation; (0, 0) for fewer than 2 values.
fn mean_stdev(v: &[f64]) -> (f64, f64) {
    if v.len() <= 1 {
        return (0.0, 0.0);
    }
    let mean = v.iter().fold(0.0, |a, x| a + x) / v.len() as f64;
    let mut stdev = 0.0;
    for x in v {
        stdev += (x - mean) * (x - mean);
    }
    stdev /= (v.len() - 1) as f64;
    (mean, stdev.sqrt())
}

/// `update_elevation_thr` and `update_flatness_thr`.
fn update_thresholds(st: &mut AdaptiveState, p: &PatchworkParams) {
    for i in 0..p.num_rings_of_interest {
        if st.update_elevation[i].is_empty() {
            continue;
        }
        let (mean, stdev) = mean_stdev(&st.update_elevation[i]);
        if i == 0 {
            st.elevation_thr[i] = mean + 3.0 * stdev;
            st.sensor_height = -mean;
        } else {
            st.elevation_thr[i] = mean + 2.0 * stdev;
        }
        trim_front(&mut st.update_elevation[i], p.max_elevation_storage);
    }
    for i in 0..p.num_rings_of_interest {
        if st.update_flatness[i].len() <= 1 {
            break;
        }
        let (mean, stdev) = mean_stdev(&st.update_flatness[i]);
        st.flatness_thr[i] = mean + stdev;
        trim_front(&mut st.update_flatness[i], p.max_flatness_storage);
    }
}

fn trim_front(v: &mut Vec<f64>, keep: usize) {
    if v.len() > keep {
        v.drain(..v.len() - keep);
    }
}

/// Eigen's `minCoeff` (first minimum).
fn min_coeff(v: &[f32; 3]) -> f32 {
    let mut m = v[0];
    for &x in &v[1..] {
        if x < m {
            m = x;
        }
    }
    m
}

fn check_finite(xyz: &[[f32; 3]], intensity: Option<&[f32]>) -> Result<(), GroundError> {
    const AXES: [&str; 3] = ["x", "y", "z"];
    for (i, p) in xyz.iter().enumerate() {
        for (k, v) in p.iter().enumerate() {
            if !v.is_finite() {
                return Err(GroundError::NonFinite {
                    index: i,
                    field: AXES[k],
                    value: *v,
                });
            }
        }
        if let Some(int) = intensity
            && !int[i].is_finite()
        {
            return Err(GroundError::NonFinite {
                index: i,
                field: "intensity",
                value: int[i],
            });
        }
    }
    Ok(())
}

/// `extract_piecewiseground` for one patch (sorted here): fills `flags` with the fate of each
/// point in the plane fit and returns the final plane.
fn fit_patch(
    zone: usize,
    pts: &mut [Pt],
    flags: &mut [u8],
    fp: &FitParams,
    initial: Plane,
) -> PatchResult {
    sort_by_z(pts);
    let mut plane = initial;
    let mut first_fit = None;

    // 1. R-VPF: in zone 0, peel vertical structure off the bottom. In the other zones the
    // reference fits once and breaks; R-GPF overwrites that fit, so it is skipped here.
    if fp.enable_rvpf && zone == 0 {
        for _ in 0..fp.num_iter {
            let fitted = fit_seeds(zone, pts, flags, fp.th_seeds_v, fp, &mut plane);
            first_fit.get_or_insert(fitted);
            if (plane.normal[2] as f64) < fp.uprightness_thr {
                for (p, f) in pts.iter().zip(flags.iter_mut()) {
                    if *f == ACTIVE && plane.signed_distance(p).abs() < fp.th_dist_v {
                        *f = VERTICAL;
                    }
                }
            } else {
                break;
            }
        }
    }

    // 2. R-GPF.
    let fitted = fit_seeds(zone, pts, flags, fp.th_seeds, fp, &mut plane);
    first_fit.get_or_insert(fitted);
    for i in 0..fp.num_iter {
        let mut m = Moments::default();
        if i + 1 < fp.num_iter {
            for (p, &f) in pts.iter().zip(flags.iter()) {
                if f == ACTIVE && plane.signed_distance(p) < fp.th_dist {
                    m.add(p);
                }
            }
        } else {
            for (p, f) in pts.iter().zip(flags.iter_mut()) {
                if *f == ACTIVE {
                    if plane.signed_distance(p) < fp.th_dist {
                        *f = PLANE_GROUND;
                        m.add(p);
                    } else {
                        *f = PLANE_NONGROUND;
                    }
                }
            }
        }
        m.fit(&mut plane);
    }
    PatchResult {
        plane,
        stale_start: first_fit == Some(false),
    }
}

/// `std::sort(.., point_z_cmp)`. Ties in z come out in input order here and in some other
/// order in libstdc++'s introsort, which only changes the order of f64 sums. Sorts
/// (order-preserving integer key of z, position) pairs: fewer instructions than sorting the
/// points with a float comparison.
fn sort_by_z(pts: &mut [Pt]) {
    if pts.len() <= 1 {
        return;
    }
    let mut keys: Vec<u64> = pts
        .iter()
        .enumerate()
        .map(|(i, p)| (f32_order_key(p.z) as u64) << 32 | i as u64)
        .collect();
    keys.sort_unstable();
    let sorted: Vec<Pt> = keys
        .iter()
        .map(|k| pts[(*k & 0xffff_ffff) as usize])
        .collect();
    pts.copy_from_slice(&sorted);
}

/// A u32 whose order is the order of the (non-NaN) f32 values, with -0 == +0 as `<` has it.
#[inline]
fn f32_order_key(v: f32) -> u32 {
    let b = (v + 0.0).to_bits(); // -0.0 + 0.0 = +0.0
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}

/// The outcome of [`fit_patch`].
#[derive(Debug, Clone, Copy)]
struct PatchResult {
    plane: Plane,
    /// The first seed set was empty, so the result depends on the plane it started from.
    stale_start: bool,
}

/// `extract_initial_seeds` + `estimate_plane` on the active points (sorted by z); false when
/// there was no seed (the plane is then left as it was).
fn fit_seeds(
    zone: usize,
    pts: &[Pt],
    flags: &[u8],
    th_seed: f64,
    fp: &FitParams,
    plane: &mut Plane,
) -> bool {
    let mut active = pts
        .iter()
        .zip(flags)
        .filter(|(_, f)| **f == ACTIVE)
        .map(|(p, _)| p)
        .peekable();
    // Zone 0: skip points below the adaptive margin when computing the LPR.
    let mut rest = active.clone();
    if zone == 0 {
        while rest.next_if(|p| (p.z as f64) < fp.margin_z).is_some() {}
    }
    let mut sum = 0.0f64;
    let mut cnt = 0usize;
    for p in rest.take(fp.num_lpr) {
        sum += p.z as f64;
        cnt += 1;
    }
    let lpr_height = if cnt != 0 { sum / cnt as f64 } else { 0.0 };
    let limit = lpr_height + th_seed;
    let mut m = Moments::default();
    // Sorted: the seeds are a prefix of the active points.
    let mut any = false;
    while let Some(p) = active.next_if(|p| (p.z as f64) < limit) {
        m.add(p);
        any = true;
    }
    m.fit(plane);
    any
}

#[cfg(test)]
mod binning_tests {
    use super::*;

    /// `pc2czm` written as the reference writes it.
    fn reference_patch(czm: &Czm, x: f32, y: f32, min_range: f64, max_range: f64) -> Option<u32> {
        let (x, y) = (x as f64, y as f64);
        let r = x.hypot(y);
        if !(r <= max_range && r > min_range) {
            return None;
        }
        let a = y.atan2(x);
        let theta = if a >= 0.0 { a } else { a + 2.0 * PI };
        let k = czm.zone_of(r);
        let ring = (((r - czm.min_ranges[k]) / czm.ring_sizes[k]) as usize).min(czm.rings[k] - 1);
        let sector = ((theta / czm.sector_sizes[k]) as usize).min(czm.sectors[k] - 1);
        Some((czm.offsets[k] + ring * czm.sectors[k] + sector) as u32)
    }

    #[test]
    fn fast_binning_is_the_reference_binning() {
        let p = PatchworkParams::default();
        let czm = Czm::new(&p);
        let (lo, hi) = (p.min_range, p.max_range);
        let mut state = 0x1234_5678_9abc_def0u64;
        let mut unit = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut checked = 0usize;
        let mut check = |x: f32, y: f32| {
            assert_eq!(
                czm.patch_of(x, y, lo, hi),
                reference_patch(&czm, x, y, lo, hi),
                "point ({x:e}, {y:e})"
            );
            checked += 1;
        };
        // Random points over and beyond the model.
        for _ in 0..200_000 {
            let r = unit() * 90.0;
            let a = unit() * 2.0 * PI;
            check((r * a.cos()) as f32, (r * a.sin()) as f32);
        }
        // On and next to every sector edge of every zone, and on the axes.
        let nudge = |v: f32, k: i32| f32::from_bits((v.to_bits() as i64 + k as i64) as u32);
        for k in 0..ZONES {
            for j in 0..=czm.sectors[k] {
                let a = j as f64 * czm.sector_sizes[k];
                for _ in 0..20 {
                    let r = czm.min_ranges[k] + unit() * czm.ring_sizes[k] * czm.rings[k] as f64;
                    let (x, y) = ((r * a.cos()) as f32, (r * a.sin()) as f32);
                    for dx in -2..=2 {
                        for dy in -2..=2 {
                            check(nudge(x, dx), nudge(y, dy));
                        }
                    }
                }
            }
            // On and next to every ring edge.
            for i in 0..=czm.rings[k] {
                let e = czm.min_ranges[k] + i as f64 * czm.ring_sizes[k];
                for _ in 0..50 {
                    let a = unit() * 2.0 * PI;
                    let (x, y) = ((e * a.cos()) as f32, (e * a.sin()) as f32);
                    for dx in -2..=2 {
                        for dy in -2..=2 {
                            check(nudge(x, dx), nudge(y, dy));
                        }
                    }
                }
            }
        }
        for (x, y) in [
            (5.0f32, 0.0f32),
            (5.0, -0.0),
            (-5.0, 0.0),
            (-5.0, -0.0),
            (0.0, 5.0),
            (0.0, -5.0),
            (80.0, 0.0),
            (2.7, 0.0),
        ] {
            check(x, y);
        }
        assert!(checked > 250_000, "{checked}");
    }

    #[test]
    fn the_polynomial_arctangent_is_within_its_bound() {
        let mut worst = 0.0f64;
        let n = 2_000_000;
        for i in 0..n {
            let a = 2.0 * PI * (i as f64 + 0.37) / n as f64;
            for r in [0.5, 7.0, 79.0] {
                let (x, y) = (r * a.cos(), r * a.sin());
                let exact = {
                    let t = y.atan2(x);
                    if t >= 0.0 { t } else { t + 2.0 * PI }
                };
                worst = worst.max((fast_theta(x, y) - exact).abs());
            }
        }
        assert!(worst < 1e-9, "{worst:e}");
        assert!(worst * 10.0 < ANGLE_MARGIN);
    }
}
