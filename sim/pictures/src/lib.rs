//! Pictures (plotters, PNG): the map canvas with terrain colours and hazard footprints
//! that the rehearsal's traverse and the evaluation's trajectories are drawn on, and the
//! picture tools (`rover-pictures`, `risk-pictures`, `guidance-1d`).

pub mod traverse;

pub use traverse::*;
