//! The deep-space link simulator process. See `link --help`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::Parser;
use link::{LinkConfig, run};
use shared::clock::MissionClock;
use shared::protocol::KeyFile;
use shared::scenario::LinkProfile;
use transport::Endpoints;

/// Store-and-forward link between the ground network and the rover network: contact
/// windows, light time, loss, duplication, reordering, rate, priorities, lifetimes.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// Link profile file (scenarios/links/*.toml).
    #[arg(long)]
    profile: PathBuf,
    /// Endpoint the ground side listens on, e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    ground_listen: Vec<String>,
    /// Endpoint the ground side connects to (e.g. a zenohd router on the ground network).
    #[arg(long)]
    ground_connect: Vec<String>,
    /// Zenoh configuration file of the ground side.
    #[arg(long)]
    ground_zenoh_config: Option<PathBuf>,
    /// Endpoint the rover side listens on, e.g. tcp/127.0.0.1:7448.
    #[arg(long)]
    rover_listen: Vec<String>,
    #[arg(long)]
    rover_connect: Vec<String>,
    #[arg(long)]
    rover_zenoh_config: Option<PathBuf>,
    /// The link's key file (`link.keys`: `ground_hop` and `rover_hop`, the keys it
    /// shares with each side; it holds no command key). One per rover, in the order of
    /// `--rover`.
    #[arg(long, required = true)]
    key_file: Vec<PathBuf>,
    /// A rover this link serves (repeatable; default one rover named `rover`). Rovers
    /// share the relay: each gets an equal share of every window's rate and of the
    /// queues.
    #[arg(long)]
    rover: Vec<String>,
    /// Directory of the custody journal: a restarted link resumes what it had in
    /// custody. Without it custody is in memory only.
    #[arg(long)]
    state_dir: Option<PathBuf>,
    #[arg(long, default_value = shared::protocol::keys::DEFAULT_MISSION)]
    mission: String,
    #[arg(long)]
    clock_epoch_ms: Option<i64>,
    #[arg(long, default_value_t = 0.0)]
    mission_start: f64,
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Status publication period, wall milliseconds.
    #[arg(long, default_value_t = 500)]
    status_period_ms: u64,
    /// Write the final link status (counters) to this JSON file on exit.
    #[arg(long)]
    status_out: Option<PathBuf>,
    /// Lock-step: mission time advances only with the rehearsal's ticks (no wall-clock
    /// pacing); message ids come from a seeded generator.
    #[arg(long)]
    lockstep: bool,
    /// Rehearsal seed, mixed into the link profile's seed (loss, duplication,
    /// reordering) and, in lock-step, the message ids.
    #[arg(long)]
    seed: Option<u64>,
}

fn main() {
    transport::logging::init("info,zenoh=warn");
    if let Err(e) = real_main(Args::parse()) {
        eprintln!("link: error: {e:#}");
        std::process::exit(1);
    }
}

fn real_main(a: Args) -> anyhow::Result<()> {
    let mut profile = LinkProfile::load(&a.profile)?;
    if let Some(seed) = a.seed {
        profile.seed = shared::protocol::mix_seed(profile.seed, seed);
    }
    if a.lockstep {
        shared::clock::lockstep::set(a.mission_start);
        shared::protocol::MessageId::seed_all(shared::protocol::mix_seed(
            a.seed.unwrap_or(0),
            shared::protocol::SEED_LINK,
        ));
    }
    let names = if a.rover.is_empty() {
        vec![shared::protocol::keys::DEFAULT_ROVER.to_string()]
    } else {
        a.rover.clone()
    };
    if names.len() != a.key_file.len() {
        anyhow::bail!(
            "{} rovers (--rover) but {} key files (--key-file): give one key file per rover, in the same order",
            names.len(),
            a.key_file.len()
        );
    }
    let mut rovers = Vec::new();
    for (name, path) in names.into_iter().zip(&a.key_file) {
        shared::protocol::keys::check_name("rover", &name)?;
        let keys = KeyFile::load(path)?;
        rovers.push(link::RoverLink {
            name,
            ground_key: keys.key("ground_hop")?,
            rover_key: keys.key("rover_hop")?,
        });
    }
    let clock = MissionClock::new(
        a.clock_epoch_ms.unwrap_or_else(shared::clock::unix_ms_now),
        a.mission_start,
        a.time_scale,
    )?;
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed))?;
    run(
        LinkConfig {
            ground: Endpoints {
                listen: a.ground_listen,
                connect: a.ground_connect,
                config_file: a.ground_zenoh_config,
            },
            rover: Endpoints {
                listen: a.rover_listen,
                connect: a.rover_connect,
                config_file: a.rover_zenoh_config,
            },
            profile,
            mission: a.mission,
            rovers,
            clock,
            status_period: Duration::from_millis(a.status_period_ms.max(10)),
            status_out: a.status_out,
            lockstep: a.lockstep,
            state_dir: a.state_dir,
        },
        stop,
    )?;
    Ok(())
}
