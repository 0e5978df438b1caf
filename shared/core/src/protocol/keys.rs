//! Zenoh key expressions. Each network (ground side, rover side) uses the same names,
//! rooted at `rgd/<mission>`; the link process bridges them.
//!
//! | key                         | publisher -> subscriber            | payloads                     |
//! |-----------------------------|------------------------------------|------------------------------|
//! | `rgd/<m>/uplink`            | ground -> link; link -> rover      | command                      |
//! | `rgd/<m>/downlink`          | rover -> link; link -> ground      | ack, telemetry, event, bulk  |
//! | `rgd/<m>/hop_ack/uplink`    | rover -> link                      | hop_ack (of uplink bundles)  |
//! | `rgd/<m>/hop_ack/downlink`  | ground -> link                     | hop_ack (of downlink bundles)|
//! | `rgd/<m>/link/report`       | link -> the side that sent         | link_report                  |
//! | `rgd/<m>/link/status`       | link -> both sides                 | link_status                  |
//! | `rgd/<m>/ground/request`    | console, operations -> ground server (query, reply) | `ground::server` requests |
//! | `rgd/<m>/ground/state`      | ground server -> consoles          | the server's queue and stages |
//! | `rgd/<m>/ground/tap`        | ground server -> consoles          | each distinct downlink bundle, as archived |

/// Default mission name.
pub const DEFAULT_MISSION: &str = "demo";

/// Key expressions of one mission.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    pub uplink: String,
    pub downlink: String,
    pub hop_ack_uplink: String,
    pub hop_ack_downlink: String,
    pub link_report: String,
    pub link_status: String,
    /// Lock-step rehearsals only: the rehearsal's ticks (ground side: rehearsal to link;
    /// rover side: link to rover) and their acknowledgements (rover to link, link to
    /// rehearsal). See `docs/architecture.md`.
    pub lockstep_tick: String,
    pub lockstep_tock: String,
    /// Ground site only: requests to the ground command server (Zenoh queries; the
    /// reply is the server's answer) and the state it publishes (`ground::server`).
    pub ground_request: String,
    pub ground_state: String,
    pub ground_tap: String,
}

/// Errors in a mission name.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("mission name '{0}' must be 1-32 characters of a-z, 0-9, '-' or '_'")]
pub struct BadMissionName(pub String);

impl Keys {
    pub fn for_mission(mission: &str) -> Result<Self, BadMissionName> {
        let ok = !mission.is_empty()
            && mission.len() <= 32
            && mission
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_');
        if !ok {
            return Err(BadMissionName(mission.to_string()));
        }
        let root = format!("rgd/{mission}");
        Ok(Self {
            uplink: format!("{root}/uplink"),
            downlink: format!("{root}/downlink"),
            hop_ack_uplink: format!("{root}/hop_ack/uplink"),
            hop_ack_downlink: format!("{root}/hop_ack/downlink"),
            link_report: format!("{root}/link/report"),
            link_status: format!("{root}/link/status"),
            lockstep_tick: format!("{root}/lockstep/tick"),
            lockstep_tock: format!("{root}/lockstep/tock"),
            ground_request: format!("{root}/ground/request"),
            ground_state: format!("{root}/ground/state"),
            ground_tap: format!("{root}/ground/tap"),
        })
    }
}
