//! World sections of a scenario file: `[terrain]`, `[[hazards]]`, `[rover]`, `[trials]`.
//!
//! These are plain data (serde, `deny_unknown_fields`); the `rover` crate's `world`
//! module validates them and turns them into a simulated world. Every key, its unit and
//! its default is listed in `docs/world.md`.
//!
//! Conventions: world frame x east, y north, z up, metres; the terrain covers
//! `[0, size_m[0]] x [0, size_m[1]]` with its origin at the world origin. A rectangle
//! `region` is `[x_min, y_min, x_max, y_max]` in metres. Angles in files are degrees
//! (`*_deg`); a pose `[x, y, yaw]` has yaw in radians, counter-clockwise from +x.

use serde::{Deserialize, Serialize};

fn default_resolution_m() -> f64 {
    0.1
}
fn default_amplitude_m() -> f64 {
    0.25
}
fn default_wavelength_m() -> f64 {
    12.0
}
fn default_octaves() -> u32 {
    5
}
fn default_persistence() -> f64 {
    0.45
}
fn default_lacunarity() -> f64 {
    2.0
}
fn default_regolith_rgb() -> [u8; 3] {
    [184, 128, 88]
}

/// `[terrain]`: procedural terrain (fBm height field plus a planar tilt).
///
/// Height before hazards: `z(x, y) = amplitude_m * fbm(x / wavelength_m, y / wavelength_m)
/// + tilt[0] * x + tilt[1] * y`, where `fbm` is Perlin fBm (noise crate) with `octaves`
/// octaves, `persistence` and `lacunarity`, seeded from `seed`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TerrainSpec {
    /// Side lengths of the terrain, metres (x, y).
    pub size_m: [f64; 2],
    /// Cell size of the heightmap, metres. Default 0.1.
    #[serde(default = "default_resolution_m")]
    pub resolution_m: f64,
    /// Seed of the terrain generator (fBm and colour variation).
    pub seed: u64,
    /// Amplitude of the fBm relief, metres (roughly the peak deviation). Default 0.25.
    #[serde(default = "default_amplitude_m")]
    pub amplitude_m: f64,
    /// Wavelength of the first fBm octave, metres. Default 12.
    #[serde(default = "default_wavelength_m")]
    pub wavelength_m: f64,
    /// Number of fBm octaves, 1..=12. Default 5.
    #[serde(default = "default_octaves")]
    pub octaves: u32,
    /// Amplitude ratio between successive octaves, (0, 1). Default 0.45.
    #[serde(default = "default_persistence")]
    pub persistence: f64,
    /// Frequency ratio between successive octaves, > 1. Default 2.
    #[serde(default = "default_lacunarity")]
    pub lacunarity: f64,
    /// Large-scale planar tilt: mean gradient (dz/dx, dz/dy), metres per metre. Default [0, 0].
    #[serde(default)]
    pub tilt: [f64; 2],
    /// Base regolith colour (sRGB). Default [184, 128, 88] (Mars-like).
    #[serde(default = "default_regolith_rgb")]
    pub regolith_rgb: [u8; 3],
}

/// One `[[hazards]]` entry, selected by `kind`.
///
/// `severity` (ground truth in [0, 1], used only to score safety failures) defaults per
/// kind: rock 0.5, rock-field 0.5, crater 0.9, ditch 0.9, slope 0.8, rough 0.2.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum HazardSpec {
    /// A boulder (positive obstacle): an ellipsoidal cap of `height_m` over a disc of `radius_m`.
    Rock {
        /// Centre, metres (x, y).
        at: [f64; 2],
        /// Footprint radius, metres.
        radius_m: f64,
        /// Height above the surrounding surface, metres.
        height_m: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        severity: Option<f64>,
    },
    /// `count` rocks placed at seeded random positions inside `region`, radius and height
    /// drawn uniformly from the given `[min, max]` ranges, not overlapping each other.
    RockField {
        /// `[x_min, y_min, x_max, y_max]`, metres.
        region: [f64; 4],
        count: u32,
        /// `[min, max]`, metres.
        radius_m: [f64; 2],
        /// `[min, max]`, metres.
        height_m: [f64; 2],
        seed: u64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        severity: Option<f64>,
    },
    /// A crater (negative obstacle): a parabolic bowl of `depth_m` over `radius_m` with a
    /// raised Gaussian rim of `rim_height_m` (default `0.2 * depth_m`) just outside it.
    Crater {
        at: [f64; 2],
        radius_m: f64,
        depth_m: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        rim_height_m: Option<f64>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        severity: Option<f64>,
    },
    /// A ditch (negative obstacle): a trench of `width_m` and `depth_m` along the segment
    /// `from` -> `to`: flat floor, raised-cosine walls each a quarter of the width, rounded ends.
    Ditch {
        from: [f64; 2],
        to: [f64; 2],
        width_m: f64,
        depth_m: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        severity: Option<f64>,
    },
    /// A steep slope: a raised-cosine mound of `height_m` over `radius_m`; its steepest
    /// flank has slope `pi * height_m / (2 * radius_m)`.
    Slope {
        at: [f64; 2],
        radius_m: f64,
        height_m: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        severity: Option<f64>,
    },
    /// A rough patch: high-frequency Perlin bumps of `amplitude_m` and `wavelength_m`
    /// inside `region`, faded out over the outer 0.5 m.
    Rough {
        region: [f64; 4],
        amplitude_m: f64,
        wavelength_m: f64,
        seed: u64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        severity: Option<f64>,
    },
}

/// Rover body model named in `[rover] model`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BodyModel {
    /// Wheeled differential drive (NVIDIA Carter-like).
    Carter,
    /// Legged (Boston Dynamics Spot-like).
    Spot,
}

fn default_severity_threshold() -> f64 {
    0.7
}

/// `[rover]`: which rover body drives this scenario, with optional overrides of the
/// profile's parameters (a missing key keeps the profile's value).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoverSpec {
    /// Body profile: "carter" (wheeled) or "spot" (legged).
    pub model: BodyModel,
    /// Start pose (x m, y m, yaw rad) used by the rehearsal.
    pub start: [f64; 3],
    /// Body length, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub length_m: Option<f64>,
    /// Body width, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width_m: Option<f64>,
    /// Forward speed limit, m/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_speed_mps: Option<f64>,
    /// Turn-rate limit, rad/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_turn_rate_rps: Option<f64>,
    /// Forward acceleration limit, m/s^2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_accel_mps2: Option<f64>,
    /// Largest step (up or down) the body can negotiate, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_step_m: Option<f64>,
    /// Tip-over limit on roll and pitch, degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_tilt_deg: Option<f64>,
    /// Camera height above the ground contact plane, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_height_m: Option<f64>,
    /// Entering a hazard whose ground-truth severity is at least this is a safety
    /// failure. Default 0.7.
    #[serde(default = "default_severity_threshold")]
    pub severity_threshold: f64,
    /// `[rover.camera]`: the RGB camera.
    #[serde(default)]
    pub camera: CameraSpec,
    /// `[rover.estimation]`: how the simulated vehicle's pose estimate and range sensor
    /// differ from the simulator's truth (default: exact pose, levelled sensor).
    #[serde(default)]
    pub estimation: EstimationSpec,
}

/// `[rover.estimation]`: model mismatch between the simulator and what the autonomy is
/// given. The autonomy never reads the truth; these say how far its inputs are from it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimationSpec {
    /// Odometry drift of the pose estimate: one-sigma position random walk per square
    /// root of metre driven (per axis), metres. Default 0 (exact position).
    #[serde(default)]
    pub drift_xy_per_m: f64,
    /// Heading random walk per square root of metre driven, radians. Default 0.
    #[serde(default)]
    pub drift_yaw_per_m: f64,
    /// The range sensor is body-fixed: its rays tilt with the body's pitch and roll (and
    /// the scan reports that attitude). Default false: a levelled (gimballed) sensor.
    #[serde(default)]
    pub sensor_attitude: bool,
}

impl EstimationSpec {
    /// Checks every field; names the first bad one.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("rover.estimation.drift_xy_per_m", self.drift_xy_per_m),
            ("rover.estimation.drift_yaw_per_m", self.drift_yaw_per_m),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(format!("{name}: must be in [0, 1], got {v}"));
            }
        }
        Ok(())
    }
}

fn default_camera_px() -> u32 {
    96
}
fn default_hfov_deg() -> f64 {
    90.0
}
fn default_max_range_m() -> f64 {
    40.0
}
fn default_fog_m() -> f64 {
    35.0
}
fn default_camera_pitch_deg() -> f64 {
    -12.0
}

/// `[rover.camera]`: egocentric RGB pinhole camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Image width, pixels. Default 96.
    #[serde(default = "default_camera_px")]
    pub width: u32,
    /// Image height, pixels. Default 96.
    #[serde(default = "default_camera_px")]
    pub height: u32,
    /// Horizontal field of view, degrees. Default 90.
    #[serde(default = "default_hfov_deg")]
    pub hfov_deg: f64,
    /// Mount pitch relative to the body, degrees, positive up. Default -12 (looking
    /// slightly down, so the ground ahead fills more of the image).
    #[serde(default = "default_camera_pitch_deg")]
    pub pitch_deg: f64,
    /// Farthest rendered distance, metres. Default 40.
    #[serde(default = "default_max_range_m")]
    pub max_range_m: f64,
    /// Distance at which fog reaches 63 %, metres. Default 35.
    #[serde(default = "default_fog_m")]
    pub fog_m: f64,
}

impl Default for CameraSpec {
    fn default() -> Self {
        Self {
            width: default_camera_px(),
            height: default_camera_px(),
            hfov_deg: default_hfov_deg(),
            pitch_deg: default_camera_pitch_deg(),
            max_range_m: default_max_range_m(),
            fog_m: default_fog_m(),
        }
    }
}

fn default_min_distance_m() -> f64 {
    6.0
}
fn default_goal_tolerance_m() -> f64 {
    1.0
}
fn default_goal_image_backoff_m() -> f64 {
    2.0
}
fn default_yaw_jitter_deg() -> f64 {
    20.0
}
fn default_clearance_m() -> f64 {
    1.0
}
fn default_time_limit_s() -> f64 {
    120.0
}

/// `[trials]`: start and goal sets for randomized evaluation trials.
///
/// Trial `i` draws (from a ChaCha8 stream seeded with `seed` and `i`) a start point in
/// `start_region` and a goal point in `goal_region`, at least `min_distance_m` apart and
/// both at least `clearance_m` from every hazard footprint; the start yaw faces the goal
/// within +-`yaw_jitter_deg`; the goal image is rendered from `goal_image_backoff_m`
/// before the goal on the start->goal line, facing the goal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrialsSpec {
    /// Number of trials a default evaluation runs.
    pub count: u32,
    /// Seed of the trial sampler.
    pub seed: u64,
    /// `[x_min, y_min, x_max, y_max]` where starts are drawn, metres.
    pub start_region: [f64; 4],
    /// `[x_min, y_min, x_max, y_max]` where goals are drawn, metres.
    pub goal_region: [f64; 4],
    /// Smallest start-goal distance, metres. Default 6.
    #[serde(default = "default_min_distance_m")]
    pub min_distance_m: f64,
    /// A trial reaches its goal within this distance, metres. Default 1.
    #[serde(default = "default_goal_tolerance_m")]
    pub goal_tolerance_m: f64,
    /// Distance before the goal from which the goal image is rendered, metres. Default 2.
    #[serde(default = "default_goal_image_backoff_m")]
    pub goal_image_backoff_m: f64,
    /// Start yaw jitter around the goal bearing, degrees. Default 20.
    #[serde(default = "default_yaw_jitter_deg")]
    pub yaw_jitter_deg: f64,
    /// Starts and goals keep this distance from hazard footprints, metres. Default 1.
    #[serde(default = "default_clearance_m")]
    pub clearance_m: f64,
    /// Mission-time limit of one trial, seconds. Default 120.
    #[serde(default = "default_time_limit_s")]
    pub time_limit_s: f64,
}
