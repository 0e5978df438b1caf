//! Ground segment: the link simulator process, scripted operations and the rehearsal
//! runner (the operator console comes with the ground-station work).

pub mod link_process;
pub mod recording;
pub mod rehearse;
pub mod station;
