//! `ground rehearse SITES.toml`: a rehearsal with two ground sites. The rover's scenario
//! runs as in a one-site rehearsal (link, rover, the scenario's timeline), but its
//! commands go through ground command servers, as in operations: a main site and a
//! backup site (`ground serve --site main|backup`, each filling its archive from the
//! other's). At `takeover_at_s` the backup takes the uplink authority; from then on the
//! timeline's commands, and the file's own `[[sites.operations]]`, go to the backup. The
//! main site stays up: what it radiated before is in effect once, anything it sends after
//! the backup's first command is refused as stale.
//!
//! ```toml
//! name = "two-sites"
//! description = "..."
//!
//! [sites]
//! scenario = "mars-sim.toml"       # the rover, its world and its timeline
//! takeover_at_s = 300.0            # mission time the backup takes over
//! takeover_operator = "carol"
//! main_operator = "alice"          # who submits the timeline at each site
//! backup_operator = "carol"
//! [[sites.operations]]             # the backup's own commands (risk, mode, keep-out,
//! at_s = 400.0                     # prediction; goals come from the scenario)
//! risk = { gamma = 0.45, alpha = 0.9, method = "projection" }
//! ```
//!
//! The run directory is a one-site rehearsal's (its station listens and records, and
//! sends nothing), plus `site-main/` and `site-backup/` (each server's journal, archive
//! and recording) and `sites.md`/`sites.json`: every request of each site with who
//! submitted it and how it ended, the takeover, and whether the two archives hold the same
//! bundles. The scenario's injected faults are not sent (a server sends only valid
//! commands). Wall clock only.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use shared::protocol::Command as Cmd;
use shared::scenario::{OpsAction, OpsEntry};

use crate::rehearse::{Children, RehearseOptions, RssLog, finish, spawn, start};
use crate::server::client::Client;
use crate::server::{RequestView, ServerState};

/// A sites file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SitesFile {
    pub name: String,
    pub description: String,
    pub sites: SitesSection,
}

/// `[sites]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SitesSection {
    /// The rover's scenario, relative to the sites file (absent in a fleet file's
    /// `[fleet.sites]`: each rover has its own).
    #[serde(default)]
    pub scenario: Option<String>,
    pub takeover_at_s: f64,
    pub takeover_operator: String,
    #[serde(default = "default_main")]
    pub main_operator: String,
    #[serde(default = "default_backup")]
    pub backup_operator: String,
    /// The second operator, at either site, who approves what the mission's policy
    /// holds for approval (a `start` before the rover's mode is known, a high gamma).
    #[serde(default = "default_approver")]
    pub approver: String,
    #[serde(default)]
    pub operations: Vec<OpsEntry>,
    /// The main site's own commands, sent to it whatever the authority (after the
    /// takeover they show the fence: refused as stale).
    #[serde(default)]
    pub main_operations: Vec<OpsEntry>,
}

fn default_main() -> String {
    "alice".into()
}

fn default_backup() -> String {
    "carol".into()
}

fn default_approver() -> String {
    "bob".into()
}

/// Whether `path` is a sites file (a TOML file with a `[sites]` table).
pub fn is_sites(path: &Path) -> bool {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| t.parse::<toml::Table>().ok())
        .is_some_and(|t| t.contains_key("sites"))
}

/// One site's part of `sites.json`.
#[derive(Debug, Serialize)]
pub struct SiteReport {
    pub site: String,
    pub requests: Vec<RequestView>,
    pub authority: Option<crate::server::Authority>,
    pub archived: u64,
    pub next_seq: u64,
}

/// `sites.json`.
#[derive(Debug, Serialize)]
pub struct SitesReport {
    pub name: String,
    pub takeover_at_s: f64,
    pub sites: Vec<SiteReport>,
    /// Distinct bundles in each archive, and how many only one of them holds.
    pub archive_main: usize,
    pub archive_backup: usize,
    pub only_main: usize,
    pub only_backup: usize,
    /// Timeline entries not sent (injected faults).
    pub skipped: Vec<String>,
}

fn resolve(path: &Path, rel: &str) -> PathBuf {
    let p = Path::new(rel);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        path.parent().unwrap_or(Path::new(".")).join(p)
    }
}

fn archive_ids(dir: &Path) -> std::collections::HashSet<shared::protocol::MessageId> {
    crate::server::read_archive(dir)
        .map(|(recs, _)| {
            recs.iter()
                .filter_map(|r| shared::protocol::Envelope::decode_unverified(&r.bytes).ok())
                .map(|e| e.id)
                .collect()
        })
        .unwrap_or_default()
}

fn command_of(op: &OpsEntry, i: usize) -> anyhow::Result<Cmd> {
    let a = op
        .action()
        .map_err(|e| anyhow::anyhow!("[[sites.operations]] {i}: {e}"))?;
    Ok(match a {
        OpsAction::Risk(settings) => Cmd::RiskSettings { settings },
        OpsAction::Mode(mode) => Cmd::Mode { mode },
        OpsAction::KeepOut(zones) => Cmd::KeepOut {
            zones: zones.to_vec(),
        },
        OpsAction::Prediction(period_s) => Cmd::PredictionState { period_s },
        OpsAction::Goal(_) | OpsAction::Route(_) => {
            bail!("[[sites.operations]] {i}: goals and routes come from the rover's scenario")
        }
        OpsAction::Inject(_) => bail!("[[sites.operations]] {i}: a server sends no faults"),
    })
}

/// Runs a two-site rehearsal; returns its report (also in the run directory).
pub fn run(path: &Path, opts: &RehearseOptions) -> anyhow::Result<(SitesReport, PathBuf)> {
    if opts.lockstep.is_some() {
        bail!(
            "{}: a two-site rehearsal runs on the wall clock",
            path.display()
        );
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let f: SitesFile =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let s = &f.sites;
    s.check()
        .map_err(|e| anyhow::anyhow!("{}: [sites] {e}", path.display()))?;
    let Some(rel) = &s.scenario else {
        bail!("{}: [sites] needs scenario = \"FILE\"", path.display());
    };
    let scenario = resolve(path, rel);
    let mut o = opts.clone();
    o.scenario = scenario;
    if o.out.is_none() {
        o.out = Some(PathBuf::from("logs").join(format!(
            "{}-{}",
            f.name,
            shared::clock::unix_ms_now() / 1000
        )));
    }
    let r = start(&o)?;
    let (report, _, dir) = drive(&f.name, s, r, opts)?;
    Ok((report, dir))
}

impl SitesSection {
    /// Names, times and commands, each error naming its field.
    pub fn check(&self) -> anyhow::Result<()> {
        self.commands().map(|_| ())
    }

    /// The backup's and the main site's own commands, by time.
    #[allow(clippy::type_complexity)]
    fn commands(&self) -> anyhow::Result<(Vec<(f64, f64, Cmd)>, Vec<(f64, f64, Cmd)>)> {
        let s = self;
        for (what, name) in [
            ("takeover_operator", &s.takeover_operator),
            ("main_operator", &s.main_operator),
            ("backup_operator", &s.backup_operator),
            ("approver", &s.approver),
        ] {
            crate::server::policy::check_name(name).map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
        }
        if !(s.takeover_at_s.is_finite() && s.takeover_at_s >= 0.0) {
            bail!(
                "takeover_at_s must be a mission time >= 0, got {}",
                s.takeover_at_s
            );
        }
        let mut backup_ops = Vec::new();
        for (i, op) in s.operations.iter().enumerate() {
            backup_ops.push((op.at_s, op.lifetime(), command_of(op, i)?));
        }
        backup_ops.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut main_ops = Vec::new();
        for (i, op) in s.main_operations.iter().enumerate() {
            main_ops.push((op.at_s, op.lifetime(), command_of(op, i)?));
        }
        main_ops.sort_by(|a, b| a.0.total_cmp(&b.0));
        Ok((backup_ops, main_ops))
    }
}

/// What a two-site rehearsal does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Due {
    /// The backup takes the uplink authority.
    Takeover,
    /// The scenario's next timeline command (through the site that holds the authority).
    Timeline,
    /// The backup's next own command.
    Backup,
    /// The main site's next own command.
    Main,
}

/// The earliest of what is due at mission time `now`, given whether the takeover (at
/// `takeover_at`) was `taken` and the time of each source's next event (`None`: nothing
/// left): in mission-time order, the takeover first among equal times, so that however
/// late the loop runs (the servers came up late on a loaded machine; at 60x one wall
/// second is a mission minute) the timeline's commands due before the takeover still go
/// through the main site, before it. The backup's own commands wait for its authority.
fn next_due(
    now: f64,
    taken: bool,
    takeover_at: f64,
    timeline: Option<f64>,
    backup: Option<f64>,
    main: Option<f64>,
) -> Option<Due> {
    [
        (!taken).then_some((takeover_at, Due::Takeover)),
        timeline.map(|t| (t, Due::Timeline)),
        backup.map(|t| (t.max(takeover_at), Due::Backup)),
        main.map(|t| (t, Due::Main)),
    ]
    .into_iter()
    .flatten()
    .filter(|&(t, _)| t <= now)
    // Stable: the first of equal times wins (the sources' order above).
    .min_by(|a, b| a.0.total_cmp(&b.0))
    .map(|(_, d)| d)
}

/// Runs the two sites over a started rehearsal `r` (its link, rover and listening
/// station) as `s` says, then finishes it: `sites.md`/`sites.json` and the rehearsal's
/// own report in its run directory. Returns both reports.
pub fn drive(
    name: &str,
    s: &SitesSection,
    mut r: crate::rehearse::Started,
    opts: &RehearseOptions,
) -> anyhow::Result<(SitesReport, crate::rehearse::Report, PathBuf)> {
    let (backup_ops, main_ops) = s.commands()?;
    let run_dir = r.run_dir.clone();
    let keys = r.station.keys().clone();
    let ports = (transport::free_local_port()?, transport::free_local_port()?);
    let server = |site: &str, peer: &str, listen: u16, extra: &[String]| {
        let mut a = vec![
            "serve".to_string(),
            "--run".into(),
            run_dir.display().to_string(),
            "--site".into(),
            site.into(),
            "--peer-site".into(),
            peer.into(),
            "--state-dir".into(),
            run_dir.join(format!("site-{site}")).display().to_string(),
            "--listen".into(),
            format!("tcp/127.0.0.1:{listen}"),
        ];
        a.extend(extra.iter().cloned());
        a
    };
    let main_args = server("main", "backup", ports.0, &[]);
    let backup_args = server(
        "backup",
        "main",
        ports.1,
        &[
            "--connect".into(),
            r.ground_endpoint.clone(),
            "--connect".into(),
            format!("tcp/127.0.0.1:{}", ports.0),
        ],
    );
    let servers = Children(
        vec![
            (
                "site-main".into(),
                spawn("ground", &main_args, &run_dir.join("site-main.log"))?,
            ),
            (
                "site-backup".into(),
                spawn("ground", &backup_args, &run_dir.join("site-backup.log"))?,
            ),
        ],
        RssLog::default(),
    );
    let connect = |port: u16, site: &str| -> anyhow::Result<Client> {
        let sk = keys.site(site)?;
        let c = Client::connect(&[format!("tcp/127.0.0.1:{port}")], None, &sk)?;
        c.state(Duration::from_secs(20))
            .with_context(|| format!("site {site} did not come up"))?;
        Ok(c)
    };
    let main = connect(ports.0, "main")?;
    let backup = connect(ports.1, "backup")?;
    println!(
        "two sites: main and backup command servers up; the backup takes over at t = {} s",
        s.takeover_at_s
    );
    let t_out = Duration::from_secs(10);
    // A request the policy holds waits for the second operator, who approves it.
    let submit = |client: &Client, site: &str, op: &str, c: Cmd, life: f64, now: f64| {
        let mut q = client.submit(op, c, Some(life), t_out)?;
        let held = q.hazard.clone();
        if q.status == crate::server::RequestStatus::AwaitingApproval {
            q = client.approve(&s.approver, q.id, t_out)?;
        }
        println!(
            "[mission t = {now:>9.1} s] {op} at site {site}: request {} (seq {:?}): {}{}",
            q.id,
            q.seq,
            q.description,
            held.map(|h| format!(" (held: {h}; approved by {})", s.approver))
                .unwrap_or_default()
        );
        anyhow::Ok(())
    };
    let mut skipped = Vec::new();
    let mut next = 0usize;
    let mut next_backup = 0usize;
    let mut next_main = 0usize;
    let mut taken = false;
    let wall0 = Instant::now();
    let ended_because = loop {
        let now = r.clock.now();
        // Everything due, in mission-time order (`next_due`).
        loop {
            let due = next_due(
                now,
                taken,
                s.takeover_at_s,
                r.actions.get(next).map(|a| a.0),
                backup_ops.get(next_backup).map(|op| op.0),
                main_ops.get(next_main).map(|op| op.0),
            );
            match due {
                None => break,
                Some(Due::Takeover) => {
                    backup.takeover(&s.takeover_operator, t_out)?;
                    println!(
                        "[mission t = {now:>9.1} s] {} takes the uplink authority at the backup site",
                        s.takeover_operator
                    );
                    taken = true;
                }
                Some(Due::Timeline) => {
                    let (_, life, cmd, inj) = &r.actions[next];
                    match (cmd, inj) {
                        (Some(c), _) => {
                            let (site, client, op) = if taken {
                                ("backup", &backup, &s.backup_operator)
                            } else {
                                ("main", &main, &s.main_operator)
                            };
                            submit(client, site, op, c.clone(), *life, now)?;
                        }
                        (None, Some(i)) => skipped.push(format!("{i:?}")),
                        _ => {}
                    }
                    next += 1;
                }
                Some(Due::Backup) => {
                    let (_, life, c) = &backup_ops[next_backup];
                    submit(&backup, "backup", &s.backup_operator, c.clone(), *life, now)?;
                    next_backup += 1;
                }
                Some(Due::Main) => {
                    let (_, life, c) = &main_ops[next_main];
                    submit(&main, "main", &s.main_operator, c.clone(), *life, now)?;
                    next_main += 1;
                }
            }
        }
        r.station.poll();
        r.children.1.sample(&r.children.0);
        for (name, c) in &mut r.children.0 {
            if let Ok(Some(status)) = c.try_wait() {
                bail!(
                    "{name} exited during the rehearsal ({status}); see {}",
                    run_dir.join(format!("{name}.log")).display()
                );
            }
        }
        if now >= r.duration {
            break format!("reached the scenario duration ({} s)", r.duration);
        }
        if !opts.full_duration
            && taken
            && next == r.actions.len()
            && next_backup == backup_ops.len()
            && next_main == main_ops.len()
            && wall0.elapsed() > Duration::from_secs(1)
        {
            let settled = |st: &ServerState| {
                st.requests.iter().all(|q| match q.status {
                    crate::server::RequestStatus::Cancelled => true,
                    crate::server::RequestStatus::AwaitingApproval => false,
                    crate::server::RequestStatus::Sent => {
                        q.record.as_ref().is_some_and(|c| c.settled())
                    }
                })
            };
            if let (Ok(a), Ok(b)) = (main.state(t_out), backup.state(t_out))
                && settled(&a)
                && settled(&b)
            {
                break "every command of both sites settled".into();
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    // The two archives exchange their last bundles (a sync round a second): wait until
    // they hold the same, for at most 15 s (the report says if they do not).
    // The comparison is taken then: the rover goes on downlinking, and a bundle that one
    // server has archived and the other not yet would otherwise count as a difference.
    let until = Instant::now() + Duration::from_secs(15);
    let mut last_check = Instant::now();
    let mut compared = None;
    while Instant::now() < until {
        r.station.poll();
        if last_check.elapsed() >= Duration::from_millis(500) {
            last_check = Instant::now();
            let (m, b) = (
                archive_ids(&run_dir.join("site-main")),
                archive_ids(&run_dir.join("site-backup")),
            );
            if m == b {
                compared = Some((m, b));
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let (a, b) = (main.state(t_out)?, backup.state(t_out)?);
    main.close();
    backup.close();
    drop(servers);
    let (am, ab) = compared.unwrap_or_else(|| {
        (
            archive_ids(&run_dir.join("site-main")),
            archive_ids(&run_dir.join("site-backup")),
        )
    });
    let site = |st: ServerState| SiteReport {
        site: st.site.clone(),
        authority: st.authority.clone(),
        archived: st.archived,
        next_seq: st.next_seq,
        requests: st.requests,
    };
    let report = SitesReport {
        name: name.to_string(),
        takeover_at_s: s.takeover_at_s,
        sites: vec![site(a), site(b)],
        archive_main: am.len(),
        archive_backup: ab.len(),
        only_main: am.difference(&ab).count(),
        only_backup: ab.difference(&am).count(),
        skipped,
    };
    std::fs::write(
        run_dir.join("sites.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    std::fs::write(run_dir.join("sites.md"), markdown(&report))?;
    let (rehearsal, _) = finish(r, ended_because)?;
    println!("sites report: {}", run_dir.join("sites.md").display());
    Ok((report, rehearsal, run_dir))
}

/// `sites.md`.
pub fn markdown(r: &SitesReport) -> String {
    let mut m = format!(
        "# Two-site rehearsal {}\n\nThe backup site took the uplink authority at mission \
         t = {} s. The rehearsal's own station only listened: the commands are the \
         servers' (below; `report.md` beside this file has the rover's side).\n\n\
         Archives: main {} bundles, backup {} bundles; only at main {}, only at the \
         backup {}.\n\n",
        r.name, r.takeover_at_s, r.archive_main, r.archive_backup, r.only_main, r.only_backup
    );
    for s in &r.sites {
        m += &format!(
            "## Site {}\n\n{}\n\n| request | by | command | seq | stage | answer | applied |\n|---|---|---|---|---|---|---|\n",
            s.site,
            match &s.authority {
                Some(a) => format!(
                    "{} took the uplink authority at t = {:.1} s (sequence from {}).",
                    a.operator, a.t, a.next_seq
                ),
                None => "No takeover at this site.".into(),
            }
        );
        for q in &s.requests {
            let rec = q.record.as_ref();
            m += &format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                q.id,
                q.operator,
                q.description,
                q.seq.map(|v| v.to_string()).unwrap_or("-".into()),
                q.stage.as_deref().unwrap_or("-"),
                rec.and_then(|c| c.rejection_code.clone().or(c.status.clone()))
                    .unwrap_or("-".into()),
                rec.and_then(|c| c.applied)
                    .map(|t| format!("{t:.1}"))
                    .unwrap_or("-".into())
            );
        }
        m += "\n";
    }
    if !r.skipped.is_empty() {
        m += &format!(
            "Not sent (a server sends no faults): {}.\n",
            r.skipped.join(", ")
        );
    }
    m
}

#[cfg(test)]
mod tests {
    use super::{Due, next_due};

    /// Runs the loop's order over event times as `drive` does, at one `now`.
    fn order(now: f64, timeline: &[f64], backup: &[f64], main: &[f64], at: f64) -> Vec<Due> {
        let (mut taken, mut i, mut j, mut k) = (false, 0, 0, 0);
        let mut done = Vec::new();
        while let Some(d) = next_due(
            now,
            taken,
            at,
            timeline.get(i).copied(),
            backup.get(j).copied(),
            main.get(k).copied(),
        ) {
            match d {
                Due::Takeover => taken = true,
                Due::Timeline => i += 1,
                Due::Backup => j += 1,
                Due::Main => k += 1,
            }
            done.push(d);
        }
        done
    }

    #[test]
    fn a_late_loop_sends_what_was_due_before_the_takeover_first() {
        use Due::*;
        // The servers came up at mission t = 200 s, past the takeover at 60 s: the
        // timeline's commands of 0-40 s still come before the takeover (through the main
        // site), the backup's own command after it, the main site's late one at its time.
        let timeline = [0.0, 10.0, 20.0, 25.0, 90.0];
        let done = order(200.0, &timeline, &[120.0], &[180.0], 60.0);
        assert_eq!(
            done,
            [
                Timeline, Timeline, Timeline, Timeline, Takeover, Timeline, Backup, Main
            ]
        );
        // On time, nothing is early: at t = 30 s only the first four are due.
        assert_eq!(
            order(30.0, &timeline, &[120.0], &[180.0], 60.0),
            [Timeline, Timeline, Timeline, Timeline]
        );
        // A timeline command at the takeover's own time goes after it (to the backup),
        // and a backup command scheduled before the takeover waits for it.
        assert_eq!(
            order(60.0, &[60.0], &[10.0], &[], 60.0),
            [Takeover, Timeline, Backup]
        );
    }
}
