//! Zenoh key expressions. Each network (ground side, rover side) uses the same names,
//! rooted at `rgd/<mission>/<rover>` (one root per rover: its own queue, keys, journal
//! and telemetry); the link process bridges them, for every rover it serves.
//!
//! | key                         | publisher -> subscriber            | payloads                     |
//! |-----------------------------|------------------------------------|------------------------------|
//! | `rgd/<m>/<r>/uplink`            | ground -> link; link -> rover      | command                      |
//! | `rgd/<m>/<r>/downlink`          | rover -> link; link -> ground      | ack, telemetry, event, bulk  |
//! | `rgd/<m>/<r>/hop_ack/uplink`    | rover -> link                      | hop_ack (of uplink bundles)  |
//! | `rgd/<m>/<r>/hop_ack/downlink`  | ground -> link                     | hop_ack (of downlink bundles)|
//! | `rgd/<m>/<r>/link/report`       | link -> the side that sent         | link_report                  |
//! | `rgd/<m>/<r>/link/status`       | link -> both sides                 | link_status                  |
//! | `rgd/<m>/<r>/ground/<site>/request` | console, operations, other sites -> the site's ground server (query, reply) | `ground::server` requests |
//! | `rgd/<m>/<r>/ground/<site>/state`   | ground server -> consoles          | the server's queue and stages |
//! | `rgd/<m>/<r>/ground/<site>/tap`     | ground server -> consoles          | each distinct downlink bundle, as archived |

/// Default mission name.
pub const DEFAULT_MISSION: &str = "demo";
/// Default rover (asset) name: a mission with one rover need not name it.
pub const DEFAULT_ROVER: &str = "rover";

/// Key expressions of one rover of a mission (everything under `rgd/<mission>/<rover>`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    pub mission: String,
    pub rover: String,
    /// `rgd/<mission>/<rover>`.
    pub root: String,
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
}

/// Default ground site name (`ground serve --site`).
pub const DEFAULT_SITE: &str = "main";

/// Key expressions of one ground site's command server for one rover (ground network
/// only): requests (Zenoh queries; the reply is the server's answer), the state it
/// publishes, and its live feed (`ground::server`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SiteKeys {
    pub site: String,
    pub request: String,
    pub state: String,
    pub tap: String,
}

/// A mission or rover name that cannot be a key expression chunk.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{what} name '{name}' must be 1-32 characters of a-z, 0-9, '-' or '_'")]
pub struct BadName {
    /// `"mission"`, `"rover"` or `"site"`.
    pub what: &'static str,
    pub name: String,
}

/// Checks a mission or rover name (`what` names which, for the error).
pub fn check_name(what: &'static str, name: &str) -> Result<(), BadName> {
    let ok = !name.is_empty()
        && name.len() <= 32
        && name
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(BadName {
            what,
            name: name.to_string(),
        })
    }
}

impl Keys {
    /// The keys of `rover` in `mission`.
    pub fn for_rover(mission: &str, rover: &str) -> Result<Self, BadName> {
        check_name("mission", mission)?;
        check_name("rover", rover)?;
        let root = format!("rgd/{mission}/{rover}");
        Ok(Self {
            uplink: format!("{root}/uplink"),
            downlink: format!("{root}/downlink"),
            hop_ack_uplink: format!("{root}/hop_ack/uplink"),
            hop_ack_downlink: format!("{root}/hop_ack/downlink"),
            link_report: format!("{root}/link/report"),
            link_status: format!("{root}/link/status"),
            lockstep_tick: format!("{root}/lockstep/tick"),
            lockstep_tock: format!("{root}/lockstep/tock"),
            root,
            mission: mission.to_string(),
            rover: rover.to_string(),
        })
    }

    /// The keys of ground site `site`'s server for this rover:
    /// `rgd/<mission>/<rover>/ground/<site>/...`.
    pub fn site(&self, site: &str) -> Result<SiteKeys, BadName> {
        check_name("site", site)?;
        let r = format!("{}/ground/{site}", self.root);
        Ok(SiteKeys {
            site: site.to_string(),
            request: format!("{r}/request"),
            state: format!("{r}/state"),
            tap: format!("{r}/tap"),
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn keys_carry_the_mission_and_the_rover() {
        let k = Keys::for_rover("demo", "alpha").unwrap();
        assert_eq!(k.uplink, "rgd/demo/alpha/uplink");
        assert_eq!(
            k.site("main").unwrap().tap,
            "rgd/demo/alpha/ground/main/tap"
        );
        assert_eq!(
            k.site("backup").unwrap().request,
            "rgd/demo/alpha/ground/backup/request"
        );
        assert!(k.site("Main").is_err());
        let other = Keys::for_rover("demo", "beta").unwrap();
        assert_ne!(k.downlink, other.downlink);
        let e = Keys::for_rover("demo", "Alpha").unwrap_err();
        assert_eq!(
            e.to_string(),
            "rover name 'Alpha' must be 1-32 characters of a-z, 0-9, '-' or '_'"
        );
        let e = Keys::for_rover("a/b", "alpha").unwrap_err();
        assert_eq!(e.what, "mission");
        assert!(Keys::for_rover("demo", "").is_err());
        assert!(Keys::for_rover("demo", &"x".repeat(33)).is_err());
    }
}
