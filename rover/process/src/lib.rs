//! The rover process as a library: [`process::run`] (Zenoh I/O, command gate, control
//! cycle) around the autonomy and a [`process::HostVehicle`]; [`simulated`] (feature
//! `sim`) is the simulated vehicle of rehearsals; [`replay`] verifies a flight
//! recording.

pub mod process;
pub mod replay;
#[cfg(feature = "sim")]
pub mod simulated;
