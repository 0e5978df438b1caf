//! Ground segment: the link simulator process, scripted operations and the rehearsal
//! runner, the operator console (`console`) and the recordings (MCAP, rerun).

pub mod console;
pub mod link_process;
pub mod recording;
pub mod rehearse;
pub mod rrd;
pub mod station;
