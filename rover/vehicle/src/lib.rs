//! The autonomy's view of the vehicle.
//!
//! Everything the flight crates know of the world comes through the traits here:
//! [`Sensors`] (range returns in the sensor frame with the sensor's attitude, camera
//! frames, a pose estimate with its uncertainty), [`Actuators`] (the trajectory to
//! track for one cycle) and [`Clock`] (mission time). The simulator implements them for
//! rehearsals and evaluations; a hardware port implements them for a real vehicle.
//! Nothing here knows of a simulator: the types are plain data.
//!
//! - [`frame`]: planar poses and frame conversions (world: x east, y north, z up;
//!   rover: x forward, y left).
//! - [`image`]: camera frames.
//! - [`interfaces`]: the sensor, actuator and clock traits and the data they carry.

pub mod frame;
pub mod image;
pub mod interfaces;

pub use frame::{Pose2, wrap_angle};
pub use image::{Image, ImageError};
pub use interfaces::{
    Actuators, Clock, ManualClock, PoseEstimate, RangeReturn, RangeScan, SensorError, Sensors,
};
