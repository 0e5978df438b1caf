//! `ground rehearse FLEET.toml`: a rehearsal of several rovers of one mission that share
//! one link (one relay). Each rover drives its own scenario (its world, its goals, its
//! operations timeline) with its own keys, journal, telemetry and station; the one link
//! process serves them all (`link --rover A --key-file ... --rover B ...`), each rover
//! at an equal share of every window's rate and of the queues
//! ([`shared::scenario::LinkProfile::configs_shared`]).
//!
//! ```toml
//! name = "two-rovers"
//! description = "..."
//!
//! [fleet]
//! mission = "two-rovers"
//! link = "links/mars-relay.toml"   # the relay's profile (relative to this file)
//! time_scale = 60.0
//! mission_start_s = 0.0
//! duration_s = 3600.0
//! rovers = [
//!   { name = "alpha", scenario = "mars-sim.toml" },
//!   { name = "beta", scenario = "mars-yard-easy.toml" },
//! ]
//! ```
//!
//! The fleet's clock, duration, mission name and link profile replace those of the rovers'
//! scenarios. The run directory holds the link's log, status and custody, and one
//! directory per rover with everything a one-rover rehearsal writes (`report.md`,
//! recordings, keys); `report.md` and `report.json` at the top sum the fleet up. Each
//! rover's timeline runs in its own thread on its own Zenoh session; a rover whose
//! timeline is done (every command settled, the rover at rest) stops while the others
//! go on. Lock-step (`--lockstep`) is for one rover only: the fleet runs on the wall
//! clock.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use shared::clock::MissionClock;
use shared::protocol::{LinkStatus, MissionKeys};

use crate::rehearse::{
    Children, FleetPart, RehearseOptions, Report, RssLog, Summary, finish, run_timeline,
    set_progress_prefix, spawn, start_in,
};

/// The most rovers a fleet rehearsal runs (the link's own bound, `link::MAX_ROVERS`).
pub const MAX_FLEET: usize = 16;

/// A fleet file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FleetFile {
    pub name: String,
    pub description: String,
    pub fleet: FleetSection,
}

/// `[fleet]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FleetSection {
    pub mission: String,
    /// The relay's link profile, relative to the fleet file.
    pub link: String,
    pub time_scale: f64,
    #[serde(default)]
    pub mission_start_s: f64,
    pub duration_s: f64,
    pub rovers: Vec<FleetRover>,
    /// Two ground sites for every rover (`ground::sites`, without `scenario`): each
    /// rover's timeline goes through its own main and backup command servers, with the
    /// takeover, the backup's and the main site's own commands as given here.
    #[serde(default)]
    pub sites: Option<crate::sites::SitesSection>,
}

/// One rover of `[fleet] rovers`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FleetRover {
    pub name: String,
    /// Its scenario file (world, start, goals, operations), relative to the fleet file.
    pub scenario: String,
}

/// Whether `path` is a fleet file (a TOML file with a `[fleet]` table) rather than a
/// one-rover scenario.
pub fn is_fleet(path: &Path) -> bool {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| t.parse::<toml::Table>().ok())
        .is_some_and(|t| t.contains_key("fleet"))
}

impl FleetFile {
    /// Reads and checks a fleet file: names, bounds, and that every scenario exists.
    pub fn load(path: &Path) -> anyhow::Result<FleetFile> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let f: FleetFile =
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let bad = |m: String| anyhow::anyhow!("{}: {m}", path.display());
        let s = &f.fleet;
        shared::protocol::keys::check_name("mission", &s.mission)
            .map_err(|e| bad(e.to_string()))?;
        if s.rovers.is_empty() || s.rovers.len() > MAX_FLEET {
            return Err(bad(format!(
                "[fleet] rovers: 1 to {MAX_FLEET} rovers, got {}",
                s.rovers.len()
            )));
        }
        for (i, r) in s.rovers.iter().enumerate() {
            shared::protocol::keys::check_name("rover", &r.name)
                .map_err(|e| bad(format!("[fleet] rovers[{i}]: {e}")))?;
            if s.rovers[..i].iter().any(|o| o.name == r.name) {
                return Err(bad(format!(
                    "[fleet] rovers[{i}]: '{}' is named twice",
                    r.name
                )));
            }
            let p = f.resolve(path, &r.scenario);
            if !p.is_file() {
                return Err(bad(format!(
                    "[fleet] rovers[{i}] ('{}'): no scenario file {}",
                    r.name,
                    p.display()
                )));
            }
        }
        if !(s.time_scale.is_finite() && s.time_scale > 0.0 && s.time_scale <= 1e4) {
            return Err(bad(format!(
                "[fleet] time_scale must be in (0, 10000], got {}",
                s.time_scale
            )));
        }
        if !(s.duration_s.is_finite() && s.duration_s > 0.0 && s.duration_s <= 30.0 * 86_400.0) {
            return Err(bad(format!(
                "[fleet] duration_s must be in (0, 30 days], got {}",
                s.duration_s
            )));
        }
        if !s.mission_start_s.is_finite() {
            return Err(bad("[fleet] mission_start_s must be finite".into()));
        }
        if let Some(sites) = &s.sites {
            if sites.scenario.is_some() {
                return Err(bad(
                    "[fleet.sites] has no scenario: each rover's is in [fleet] rovers".into(),
                ));
            }
            sites
                .check()
                .map_err(|e| bad(format!("[fleet.sites] {e}")))?;
        }
        let link = f.resolve(path, &s.link);
        shared::scenario::LinkProfile::load(&link)
            .map_err(|e| bad(format!("[fleet] link: {e}")))?;
        Ok(f)
    }

    fn resolve(&self, path: &Path, rel: &str) -> PathBuf {
        let p = Path::new(rel);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            path.parent().unwrap_or(Path::new(".")).join(p)
        }
    }
}

/// One rover's line of the fleet report.
#[derive(Debug, Serialize)]
pub struct FleetRoverReport {
    pub name: String,
    pub scenario: String,
    /// Its own run directory (its `report.md`, recordings, keys).
    pub dir: PathBuf,
    pub ended_because: String,
    pub summary: Summary,
    /// Its share of the link at the end (from the link's final status).
    pub link: Option<LinkStatus>,
    /// With `[fleet.sites]`: its two sites (`sites.json` in its directory).
    pub sites: Option<crate::sites::SitesReport>,
}

/// `report.json` of a fleet rehearsal.
#[derive(Debug, Serialize)]
pub struct FleetReport {
    pub fleet: String,
    pub mission: String,
    pub time_scale: f64,
    pub rovers: Vec<FleetRoverReport>,
    /// Wall seconds of the whole run.
    pub wall_s: f64,
}

/// Runs a fleet rehearsal; returns its report (also written to the run directory).
pub fn run(path: &Path, opts: &RehearseOptions) -> anyhow::Result<(FleetReport, PathBuf)> {
    if opts.lockstep.is_some() {
        bail!(
            "{}: a fleet rehearsal runs on the wall clock; --lockstep is for one rover",
            path.display()
        );
    }
    let f = FleetFile::load(path)?;
    let s = &f.fleet;
    let run_dir = match &opts.out {
        Some(d) => d.clone(),
        None => PathBuf::from("logs").join(format!(
            "{}-{}",
            f.name,
            shared::clock::unix_ms_now() / 1000
        )),
    };
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let time_scale = opts.time_scale.unwrap_or(s.time_scale);
    // Rover processes load their model and world before the mission starts.
    let clock = MissionClock::starting_in(Duration::from_secs(3), s.mission_start_s, time_scale)?;
    let ports = (transport::free_local_port()?, transport::free_local_port()?);
    let profile = f.resolve(path, &s.link);
    let mut link_args = vec![
        "--profile".to_string(),
        profile.display().to_string(),
        "--ground-listen".into(),
        format!("tcp/127.0.0.1:{}", ports.0),
        "--rover-listen".into(),
        format!("tcp/127.0.0.1:{}", ports.1),
        "--status-out".into(),
        run_dir.join("link-status.json").display().to_string(),
        "--state-dir".into(),
        run_dir.join("link-state").display().to_string(),
        "--mission".into(),
        s.mission.clone(),
    ];
    link_args.extend(clock.to_args());
    let mut parts = Vec::new();
    for r in &s.rovers {
        let dir = run_dir.join(&r.name);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        // Keys per rover and association: a rover's keys command nothing else.
        let keys = MissionKeys::generate();
        let key_paths = keys
            .write(&dir)
            .with_context(|| format!("writing {}'s key files", r.name))?;
        link_args.extend([
            "--rover".to_string(),
            r.name.clone(),
            "--key-file".into(),
            key_paths.link.display().to_string(),
        ]);
        parts.push(FleetPart {
            rover: r.name.clone(),
            clock,
            time_scale,
            duration: s.duration_s,
            mission: s.mission.clone(),
            run_dir: dir,
            ports,
            keys,
            key_paths,
            rover_args: vec![
                "--link-profile".into(),
                profile.display().to_string(),
                "--link-share".into(),
                s.rovers.len().to_string(),
            ],
        });
    }
    println!(
        "fleet rehearsal '{}': {} rovers ({}) on one link '{}', each 1/{} of its rate; time scale {time_scale}x, duration {} s mission; run dir {}",
        f.name,
        s.rovers.len(),
        s.rovers
            .iter()
            .map(|r| r.name.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        profile.display(),
        s.rovers.len(),
        s.duration_s,
        run_dir.display()
    );
    let wall0 = Instant::now();
    let link = Children(
        vec![(
            "link".into(),
            spawn("link", &link_args, &run_dir.join("link.log"))?,
        )],
        RssLog::default(),
    );
    let mut started = Vec::new();
    for (r, part) in s.rovers.iter().zip(parts) {
        let o = RehearseOptions {
            scenario: f.resolve(path, &r.scenario),
            out: None,
            time_scale: Some(time_scale),
            full_duration: opts.full_duration,
            lockstep: None,
        };
        let st = start_in(&o, Some(part)).with_context(|| format!("starting rover {}", r.name))?;
        started.push((r.clone(), o, st));
    }
    type Outcome = (String, Report, PathBuf, Option<crate::sites::SitesReport>);
    let sites = s.sites.as_ref();
    let outcomes: Vec<anyhow::Result<Outcome>> = std::thread::scope(|sc| {
        let handles: Vec<_> = started
            .into_iter()
            .map(|(r, o, mut st)| {
                sc.spawn(move || {
                    set_progress_prefix(&format!("{}: ", r.name));
                    if let Some(sites) = sites {
                        let (sr, report, dir) = crate::sites::drive(&r.name, sites, st, &o)?;
                        return Ok((r.name, report, dir, Some(sr)));
                    }
                    let why = run_timeline(&mut st, &o)?;
                    let (report, dir) = finish(st, why)?;
                    Ok((r.name, report, dir, None))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a rover's thread panicked")))
            })
            .collect()
    });
    // The link writes its final status (every rover's share) when it stops.
    drop(link);
    let link_final: Option<serde_json::Map<String, serde_json::Value>> =
        std::fs::read_to_string(run_dir.join("link-status.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok());
    let mut rovers = Vec::new();
    let mut errors = Vec::new();
    for (r, o) in s.rovers.iter().zip(outcomes) {
        match o {
            Ok((name, report, dir, sites)) => rovers.push(FleetRoverReport {
                sites,
                link: link_final
                    .as_ref()
                    .and_then(|m| m.get(&name))
                    .and_then(|v| serde_json::from_value(v.clone()).ok()),
                name,
                scenario: r.scenario.clone(),
                dir,
                ended_because: report.ended_because,
                summary: report.summary,
            }),
            Err(e) => errors.push(format!("{}: {e:#}", r.name)),
        }
    }
    if !errors.is_empty() {
        bail!("fleet rehearsal failed: {}", errors.join("; "));
    }
    let report = FleetReport {
        fleet: f.name.clone(),
        mission: s.mission.clone(),
        time_scale,
        rovers,
        wall_s: wall0.elapsed().as_secs_f64(),
    };
    std::fs::write(
        run_dir.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    std::fs::write(run_dir.join("report.md"), markdown(&report))?;
    println!("fleet report: {}", run_dir.join("report.md").display());
    Ok((report, run_dir))
}

/// `report.md` of a fleet rehearsal: one line per rover, and each rover's share of the
/// link.
pub fn markdown(r: &FleetReport) -> String {
    let mut s = format!(
        "# Fleet rehearsal {}\n\nMission `{}`, {} rovers on one link, each an equal share of \
         every window's rate and of the queues; time scale {}x, {:.1} wall seconds. Each \
         rover's own report is in its directory.\n\n\
         | rover | scenario | commands sent / applied / rejected / unsettled | goals reached | \
         driven (m, from telemetry) | safety failures | telemetry received | ended because |\n\
         |---|---|---|---|---|---|---|---|\n",
        r.fleet,
        r.mission,
        r.rovers.len(),
        r.time_scale,
        r.wall_s
    );
    for v in &r.rovers {
        let m = &v.summary;
        s.push_str(&format!(
            "| {} | {} | {} / {} / {} / {} | {} | {:.1} | {} | {} | {} |\n",
            v.name,
            v.scenario,
            m.sent,
            m.applied,
            m.rejected,
            m.unsettled,
            m.goals_reached,
            m.driven_m,
            m.safety_failures,
            m.telemetry_received,
            v.ended_because
        ));
    }
    if r.rovers.iter().any(|v| v.sites.is_some()) {
        s.push_str(
            "\nWith two ground sites per rover the rehearsal's stations only listen: the \
             commands above are theirs (none); the sites' are below.\n",
        );
    }
    for v in &r.rovers {
        let Some(sr) = &v.sites else { continue };
        let count = |site: usize, f: &dyn Fn(&crate::server::RequestView) -> bool| {
            sr.sites
                .get(site)
                .map_or(0, |x| x.requests.iter().filter(|q| f(q)).count())
        };
        let applied =
            |q: &crate::server::RequestView| q.record.as_ref().is_some_and(|c| c.applied.is_some());
        let stale = |q: &crate::server::RequestView| {
            q.record
                .as_ref()
                .is_some_and(|c| c.rejection_code.as_deref() == Some("stale"))
        };
        s.push_str(&format!(
            "\n{}'s two sites (its `sites.md`): main applied {}, refused as stale {}; the backup (took over at t = {} s) applied {}; archives {} and {} bundles, {} only at one.\n",
            v.name,
            count(0, &applied),
            count(0, &stale),
            sr.takeover_at_s,
            count(1, &applied),
            sr.archive_main,
            sr.archive_backup,
            sr.only_main + sr.only_backup
        ));
    }
    s.push_str(
        "\nThe link per rover (its share): bundles delivered, lost, retransmitted, bytes \
         radiated, and its data rate in the contact windows (the highest of its plan).\n\n\
         | rover | uplink delivered / lost / retransmitted | uplink bytes | uplink rate bps | \
         downlink delivered / lost / retransmitted | downlink bytes | downlink rate bps |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for v in &r.rovers {
        match &v.link {
            Some(l) => {
                let (u, d) = (&l.uplink, &l.downlink);
                let rate = |s: &shared::protocol::DirectionStatus| {
                    s.contacts.iter().map(|c| c.rate_bps).fold(0.0, f64::max)
                };
                s.push_str(&format!(
                    "| {} | {} / {} / {} | {} | {} | {} / {} / {} | {} | {} |\n",
                    v.name,
                    u.counters.delivered,
                    u.counters.lost,
                    u.counters.retransmitted,
                    u.counters.bytes_radiated,
                    rate(u),
                    d.counters.delivered,
                    d.counters.lost,
                    d.counters.retransmitted,
                    d.counters.bytes_radiated,
                    rate(d)
                ));
            }
            None => s.push_str(&format!(
                "| {} | (no final link status) | | | | | |\n",
                v.name
            )),
        }
    }
    s
}
