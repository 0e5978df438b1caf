//! Ground segment: scripted operations and the rehearsal runner (which starts the link
//! and rover processes), the operator console (`console`) and the recordings (MCAP, rerun).

pub mod console;
pub mod fleet;
pub mod predict;
pub mod predict_report;
pub mod recording;
pub mod rehearse;
pub mod rrd;
pub mod server;
pub mod sites;
pub mod station;
