//! The rover's autonomy, pure over plain data: it sees the vehicle only through the
//! [`vehicle`] interfaces.
//!
//! - [`executive`]: one control cycle (map fusion, System 2, System 1, guidance,
//!   selection, arrival) from [`executive::CycleInputs`] to a
//!   [`executive::CycleReport`].
//! - [`driver`]: **the** closed-loop driver: sense, plan, act, one cycle at a time, used
//!   by the rover process, the evaluation, the closed-loop tests, the benches and the
//!   diagnosis example.
//! - [`mission`]: the mission layer in the rover process: the accepted command state
//!   (goals, routes, settings, mode) driven through the driver, safe stops, events and
//!   telemetry shaping.
//! - [`commanding`], [`journal`]: the command gate (authentication, replay window,
//!   validation, staging) and its crash-safe journal.
//! - [`prediction`]: the planner's state for the ground's prediction, and the
//!   prediction of a cycle (the rover's own decision, or a draft command's).
//! - [`recorder`]: the flight recorder (per-cycle inputs and decisions in MCAP) and its
//!   replay.

pub mod commanding;
pub mod driver;
pub mod executive;
pub mod journal;
pub mod mission;
pub mod prediction;
pub mod recorder;

pub use driver::{DriveError, Step, Vehicle, step};
pub use executive::{
    CYCLE_S, CycleInputs, CycleReport, Executive, ExecutiveConfig, ExecutiveError, Goal,
};
pub use mission::{Autonomy, AutonomyConfig, CycleOutput};
