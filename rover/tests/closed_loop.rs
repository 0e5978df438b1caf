//! Closed loop in process: the executive (System 1 through ONNX Runtime, System 2, the
//! guided sampler) drives small fixture worlds; the simulator's ground truth scores.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::sync::Arc;

use rover::executive::{ExecutiveConfig, TrialOutcome, run_trial};
use rover::guidance::GuidanceMethod;
use rover::policy::{Policy, default_model_dir};
use rover::world::sim::World;

fn drive(world: &str, method: GuidanceMethod) -> TrialOutcome {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures")
        .join(world);
    let world = Arc::new(World::load(&path).unwrap());
    let trial = world.trial(0).unwrap();
    let policy = Policy::load(&default_model_dir().unwrap()).unwrap();
    let cfg = ExecutiveConfig {
        method,
        gamma: 0.5,
        samples: 16,
        seed: 1,
        ..Default::default()
    };
    run_trial(world, &trial, policy, cfg).unwrap()
}

#[test]
fn projection_drives_to_a_goal_on_open_ground() {
    let o = drive("drive-open.toml", GuidanceMethod::projection_default());
    assert!(o.goal_success, "{o:?}");
    assert!(o.safety_failure.is_none(), "{o:?}");
    // It drove there: about the 7-8 m start-goal distance, not a wander.
    assert!((5.0..12.0).contains(&o.path_m), "{o:?}");
}

#[test]
fn vanilla_falls_into_the_crater_on_its_way_and_projection_does_not() {
    let v = drive("drive-crater.toml", GuidanceMethod::None);
    let f = v.safety_failure.as_deref().unwrap_or("none");
    assert!(f.contains("Crater"), "vanilla: {v:?}");
    let p = drive("drive-crater.toml", GuidanceMethod::projection_default());
    assert!(p.safety_failure.is_none(), "projection: {p:?}");
}
