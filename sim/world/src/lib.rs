//! The simulator: terrain, hazards, rover body, tracking controller, ground-truth safety
//! scoring, and the camera and range-sensor simulators, with [`SimVehicle`]: the
//! simulated rover behind the autonomy's sensor and actuator interfaces
//! ([`vehicle::Sensors`], [`vehicle::Actuators`]).
//!
//! - [`camera`]: the egocentric RGB camera (voxel-space rendering, survey flags).
//! - [`range`]: the range sensor (ray marching through a [`HeightField`], range noise).
//! - [`vehicle`](mod@vehicle): [`SimVehicle`], odometry drift and sensor attitude as
//!   settings.
//! - [`terrain`]: heightmap grid (fBm + tilt + stamped hazards), colour map, bilinear
//!   height, gradient, normal and slope. Implements [`crate::HeightField`].
//! - [`hazards`]: rocks, craters, ditches, steep slopes, rough patches; each stamps the
//!   heightmap and carries a ground-truth severity and a footprint region that only the
//!   safety check reads (never the autonomy).
//! - [`body`]: the "carter" (wheeled) and "spot" (legged) body profiles and their
//!   kinematics on the terrain surface.
//! - [`controller`]: waypoint-tracking PD controller at 9 Hz.
//! - [`safety`]: ground-truth safety-failure check and clearance to hazards.
//! - [`trials`]: seeded start/goal sets for randomized trials.
//! - [`ground_truth`]: traversability grid and shortest safe paths from the ground
//!   truth (experts and scoring only).
//! - [`sim`]: [`World`] (everything static) and [`Sim`] (one rover driving in it).
//!
//! Everything here is pure computation over plain arrays: no files, no clocks. The
//! scenario world sections (`shared::scenario::world`) come in as data; the
//! `rover-pictures` binary and [`World::load`] are the only places that read files.
//! The format and models are documented in `docs/world.md`.

pub mod body;
pub mod camera;
pub mod controller;
pub mod grid_ray;
pub mod ground_truth;
pub mod hazards;
pub mod range;
pub mod safety;
mod scenario_files;
pub mod sim;
pub mod terrain;
pub mod trials;
pub mod vehicle;

pub use body::{BodyProfile, BodyState, Locomotion};
pub use controller::{Command, ControllerConfig, WaypointTracker};
pub use ground_truth::TraversabilityGrid;
pub use hazards::{Hazard, HazardKind, Region};
pub use safety::{FailureKind, SafetyCheck, SafetyFailure};
pub use sim::{Sim, StepReport, World};
pub use terrain::Terrain;
pub use trials::Trial;
pub use vehicle::{OdometryDrift, SimVehicle, SimVehicleConfig, capability_of};

/// Ground-truth surface a sensor observes: height (metres, world frame) at a world
/// point. Points outside the world return `None`.
pub trait HeightField {
    fn height(&self, x: f64, y: f64) -> Option<f64>;

    /// The field as a bilinear grid, where it is one ([`Terrain`]): the range sensor then
    /// crosses its rays with the surface exactly ([`grid_ray`]) instead of marching.
    fn grid(&self) -> Option<grid_ray::GridView<'_>> {
        None
    }
}

/// A world section of a scenario that cannot be turned into a world.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// A field has a value the world cannot use; `field` is its path in the scenario
    /// file, e.g. `hazards[2].radius_m`.
    #[error("{field}: {reason}")]
    InvalidField { field: String, reason: String },
    /// A pose the simulation was asked to use lies outside the terrain.
    #[error("pose ({x:.2}, {y:.2}) is outside the terrain")]
    OffTerrain { x: f64, y: f64 },
    /// The trial sampler found no start/goal pair satisfying the constraints.
    #[error("trials: {0}")]
    Trials(String),
    /// A scenario file could not be read or parsed.
    #[error("scenario {path}: {reason}")]
    Load { path: String, reason: String },
}

/// Result alias of the world module.
pub type Result<T> = std::result::Result<T, WorldError>;

/// Builds an [`WorldError::InvalidField`].
pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> WorldError {
    WorldError::InvalidField {
        field: field.into(),
        reason: reason.into(),
    }
}

/// Checks that `value` is finite and strictly positive.
pub(crate) fn check_positive(field: &str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("must be a finite number > 0, got {value}"),
        ))
    }
}

/// Checks that `value` is finite and `>= 0`.
pub(crate) fn check_non_negative(field: &str, value: f64) -> Result<()> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("must be a finite number >= 0, got {value}"),
        ))
    }
}

/// Checks that `value` is finite.
pub(crate) fn check_finite(field: &str, value: f64) -> Result<()> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(invalid(field, format!("must be finite, got {value}")))
    }
}

/// Checks a `[x_min, y_min, x_max, y_max]` rectangle: finite and non-empty.
pub(crate) fn check_region(field: &str, r: [f64; 4]) -> Result<()> {
    if r.iter().all(|v| v.is_finite()) && r[2] > r[0] && r[3] > r[1] {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!(
                "must be [x_min, y_min, x_max, y_max] with x_max > x_min and y_max > y_min, got {r:?}"
            ),
        ))
    }
}
