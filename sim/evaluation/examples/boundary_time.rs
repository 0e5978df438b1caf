//! How much of each drive was spent along the boundary of the dangerous hazards, from the
//! poses an evaluation recorded (`trials.jsonl`), measured with the scorer's own clearance
//! (`SafetyCheck::clearance`: the body's circumscribed circle to the nearest dangerous
//! footprint; the sand trap is not dangerous to it). One CSV row per drive; used to count
//! the wall-following of projection against the filter over all discordant pairs
//! (`docs/results.md`, issue 14):
//!
//! ```text
//! cargo run --release -p evaluation --example boundary_time -- logs/test-v3/trials.jsonl \
//!     scenarios/mars-sim.toml scenarios/mars-yard-easy.toml scenarios/mars-yard-hard.toml \
//!     > logs/boundary.csv
//! ```
//!
//! Labels are quoted (an arm's label has commas). Columns: `near_s` is the time within `BAND_M` of a dangerous footprint, `near_moving_m`
//! the distance driven there (wall-following moves along it; a stop-and-back-off does
//! not), `far_from_goal_m` the largest distance from the goal after the rover first came
//! within `BAND_M` of a hazard (how far it went the wrong way round; `start_distance_m` is
//! where it began).
use std::collections::HashMap;
use std::path::Path;

use anyhow::Context as _;
use evaluation::read_jsonl;
use sim::World;

/// The band along a dangerous footprint that counts as "at the boundary", metres.
const BAND_M: f64 = 0.5;
/// Seconds per executed cycle (the executive's 4 Hz).
const CYCLE_S: f64 = 0.25;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let Some(jsonl) = args.get(1) else {
        anyhow::bail!("usage: boundary_time TRIALS.jsonl SCENARIO.toml...");
    };
    let mut worlds: HashMap<String, World> = HashMap::new();
    for p in &args[2..] {
        let path = Path::new(p);
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .with_context(|| format!("{p}: no file name"))?;
        worlds.insert(name, World::load(path)?);
    }
    let records = read_jsonl(Path::new(jsonl))?;
    println!(
        "scenario,trial,model_set,arm,rule,mismatch,gs,sf,failure,declared,stalled,latched,time_s,path_m,start_distance_m,near_s,near_moving_m,far_from_goal_m,final_distance_m,rejections_per_cycle,projections_per_cycle,safe_stops"
    );
    for r in &records {
        let Some(w) = worlds.get(&r.scenario) else {
            anyhow::bail!("{jsonl}: scenario {} not given", r.scenario);
        };
        let trial = w.trial(r.trial)?;
        let goal = trial.goal;
        let clearance = |p: [f32; 2]| {
            w.safety
                .clearance(&w.hazards, [f64::from(p[0]), f64::from(p[1])])
                .map_or(f64::INFINITY, |c| c.0)
        };
        let (mut near_s, mut near_moving_m, mut far) = (0.0, 0.0, 0.0_f64);
        let mut touched = false;
        for pair in r.poses.windows(2) {
            let c = clearance(pair[1]);
            if c <= BAND_M {
                touched = true;
                near_s += CYCLE_S;
                let d =
                    f64::from(pair[1][0] - pair[0][0]).hypot(f64::from(pair[1][1] - pair[0][1]));
                near_moving_m += d;
            }
            if touched {
                let g = (f64::from(pair[1][0]) - goal.x).hypot(f64::from(pair[1][1]) - goal.y);
                far = far.max(g);
            }
        }
        let stalled = r.stalled();
        let start_distance_m = r.poses.first().map_or(f64::NAN, |p| {
            (f64::from(p[0]) - goal.x).hypot(f64::from(p[1]) - goal.y)
        });
        println!(
            "{},{},{},\"{}\",{},{},{},{},\"{}\",{},{},{},{:.2},{:.2},{:.2},{:.2},{:.2},{:.2},{:.2},{:.1},{:.1},{}",
            r.scenario,
            r.trial,
            r.model_set,
            r.arm,
            r.rule,
            r.mismatch,
            u8::from(r.goal_success),
            u8::from(r.safety_failure),
            r.failure,
            u8::from(r.declared_arrival),
            u8::from(stalled),
            u8::from(r.latched),
            r.time_s,
            r.path_m,
            start_distance_m,
            near_s,
            near_moving_m,
            if touched { far } else { f64::NAN },
            r.final_distance_m,
            r.rejections_per_cycle,
            r.projections_per_cycle,
            r.safe_stops,
        );
    }
    Ok(())
}
