//! One safe set on both ends: the risk maps of real closed-loop drives (System 1 in ONNX
//! Runtime, System 2, the simulated vehicle), downlinked as the rover sends them (encoded
//! and decoded as payloads), give the console a safe set equal, cell for cell, to the
//! rover's own for gamma 0.2, 0.4, ..., 1.0; and the rover's own is what its decisions
//! use (a stationary trajectory at a cell's centre is safe iff the cell is in it).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::sync::Arc;

use autonomy::executive::{Executive, ExecutiveConfig, Goal};
use ground::console::state::RiskGrid;
use risk::constraint::RiskConstraint;
use shared::protocol::{Payload, PayloadKind};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures")).join(name)
}

#[test]
fn the_consoles_safe_set_is_the_rovers_in_every_cell() {
    let mut policy = Some(policy::Policy::load(&policy::default_model_dir().unwrap()).unwrap());
    let (mut cells, mut maps, mut old_wrong) = (0usize, 0usize, 0usize);
    let (mut bytes, mut dilated_bytes) = (0usize, 0usize);
    for world in ["drive-ditch-edge.toml", "drive-crater.toml"] {
        let world = Arc::new(sim::World::load(&fixture(world)).unwrap());
        let trial = world.trial(0).unwrap();
        let goal = Goal {
            id: 1,
            image: world.goal_image(&trial).unwrap(),
            route: 1,
        };
        let mut vehicle = evaluation::trial_vehicle(world.clone(), &trial, 3).unwrap();
        let cfg = ExecutiveConfig {
            samples: 8,
            ..Default::default()
        };
        let mut exec = Executive::new(
            policy.take().unwrap(),
            vehicle.capability(),
            trial.start,
            cfg,
        )
        .unwrap();
        let mut clock = vehicle::ManualClock::default();
        for cycle in 0..24u64 {
            clock.t = vehicle.sim.time_s();
            autonomy::step(
                &mut exec,
                &mut vehicle,
                &clock,
                Some(goal.clone()),
                None,
                &[],
                None,
            )
            .unwrap();
            if cycle % 3 != 0 {
                continue;
            }
            let m = exec.risk_map();
            // The downlink: the rover's bulk message, through its wire encoding.
            let img = autonomy::mission::risk_image(m, cycle).unwrap();
            dilated_bytes += img.dilated_deflate.len();
            let body = Payload::RiskMap(img).encode_body();
            bytes += body.len();
            let Payload::RiskMap(img) = Payload::decode_body(PayloadKind::RiskMap, &body).unwrap()
            else {
                panic!("not a risk map")
            };
            let grid = RiskGrid::from_image(0.0, 0.0, &img).unwrap();
            maps += 1;
            for g in [0.2f64, 0.4, 0.6, 0.8, 1.0] {
                let rover = m.footprint_safe_set(g as f32);
                let console = grid.safe_set(g).expect("the dilated layer is downlinked");
                assert_eq!(rover.len(), console.len());
                let differ = rover.iter().zip(&console).filter(|(a, b)| a != b).count();
                assert_eq!(
                    differ, 0,
                    "gamma {g}: {differ} cells differ at cycle {cycle}"
                );
                cells += rover.len();
                // What the v1 console previewed (undilated CVaR, quantised to 8 bits).
                old_wrong += rover
                    .iter()
                    .zip(&grid.cvar)
                    .filter(|(s, c)| c.is_finite() && (**c as f64 <= g) != **s)
                    .count();
                // The rover's decision for standing at each cell's centre.
                let n = m.cells();
                for iy in (0..n).step_by(7) {
                    for ix in (0..n).step_by(7) {
                        let c = m.cell_center(ix, iy);
                        let pose = vehicle::Pose2::new(c[0], c[1], 0.3);
                        let safe = guidance::is_safe(
                            risk::TrajectoryRisk::new(m, pose, g as f32).c_risk(&[[0.0, 0.0]]),
                        );
                        assert_eq!(safe, rover[ix + n * iy], "cell ({ix}, {iy}) at gamma {g}");
                    }
                }
            }
        }
        policy = Some(exec.into_policy());
    }
    eprintln!(
        "{maps} maps, {cells} cell checks equal; the v1 preview (undilated, 8-bit) would have \
         put {old_wrong} of them on the wrong side; a map message is {} bytes on average, \
         {} of them the lossless dilated layer",
        bytes / maps.max(1),
        dilated_bytes / maps.max(1)
    );
    assert!(maps >= 16);
    assert!(
        old_wrong > 0,
        "the maps hold hazards near gamma (the test can tell the sets apart)"
    );
}
