//! Sensors: what the autonomy sees of the world.
//!
//! - [`camera`]: egocentric RGB camera (perspective rendering of the terrain).
//! - [`range`]: range sensor producing an egocentric 2.5D elevation map
//!   ([`elevation_map`]) with a mean and a variance per cell, occlusion and fusion.
//!
//! The sensors see the world only through [`HeightField`] (and, for the camera, a
//! colour source), so the same code runs on any terrain source.

pub mod camera;
pub mod elevation_map;
pub mod range;

/// Ground-truth surface a sensor observes: height (metres, world frame) at a world
/// point. Points outside the world return `None`.
pub trait HeightField {
    fn height(&self, x: f64, y: f64) -> Option<f64>;
}
