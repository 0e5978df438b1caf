//! Tests of the expert and the driving data.
#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::sync::Arc;

use super::dataset::{Index, write_drive};
use super::planner::segment_free;
use super::*;
use sim::World;
use sim::ground_truth::TraversabilityGrid;

fn world(stem: &str) -> Arc<World> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../scenarios")
        .join(format!("{stem}.toml"));
    Arc::new(World::load(&path).unwrap())
}

#[test]
fn plans_are_free_end_exactly_and_pass_on_both_sides() {
    let w = world("train-rocks");
    let expert = Expert::new(&w, ExpertConfig::default());
    let grid = TraversabilityGrid::new(&w, 0.2, 0.1, 0.7);
    let mut sides = [0usize; 3];
    for i in 0..24 {
        let mut rng = drive::drive_rng(7, i);
        let spec = drive::sample_spec(&w, &expert, &mut rng).unwrap();
        let s = [spec.start.x, spec.start.y];
        let p = expert.plan(s, spec.goal, &mut rng).unwrap();
        assert_eq!(p.points[0], s);
        assert_eq!(*p.points.last().unwrap(), spec.goal);
        for seg in p.points.windows(2) {
            assert!(segment_free(&grid, seg[0], seg[1]), "drive {i}: {seg:?}");
        }
        sides[(p.side + 1) as usize] += 1;
    }
    // Via-points on both sides of the start-goal line.
    assert!(sides[0] > 2 && sides[2] > 2, "{sides:?}");
}

#[test]
fn a_drive_reaches_its_goal_and_records_consistent_arrays() {
    let w = world("train-rough");
    let expert = Expert::new(&w, ExpertConfig::default());
    let d = run_drive(&w, &expert, 3, 1).unwrap().unwrap();
    assert!(d.reached && d.failure.is_none(), "{:?}", d.failure);
    let t = d.frames.len();
    assert!(t > 20);
    assert_eq!(
        (d.poses.len(), d.waypoints.len(), d.commands.len()),
        (t, t, t)
    );
    assert!(d.frames.iter().all(|f| f.width == 64 && f.height == 64));
    // Labels: 8 waypoints ~0.3 m apart, mostly ahead of the rover.
    let mean_x: f32 = d.waypoints.iter().map(|w| w[HORIZON - 1][0]).sum::<f32>() / t as f32;
    assert!(mean_x > 1.5 && mean_x < 2.5, "{mean_x}");
    // The goal flag's magenta banner is in the goal image.
    let magenta = d
        .goal_image
        .rgb
        .chunks_exact(3)
        .filter(|p| p[0] > 150 && p[1] < 110 && p[2] > 120)
        .count();
    assert!(magenta > 3, "{magenta}");
    // Same seed and index: the same drive.
    let again = run_drive(&w, &expert, 3, 1).unwrap().unwrap();
    assert_eq!(again.poses, d.poses);
    // Written arrays read back with their shapes.
    let dir = std::env::temp_dir().join(format!("rgd-expert-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let e = write_drive(&dir, 1, "train-rough", &d).unwrap();
    assert!(e.written);
    let img: npy::Array<u8> = npy::read(&dir.join(&e.dir).join("images.npy")).unwrap();
    assert_eq!(img.shape, vec![t, 64, 64, 3]);
    let wp: npy::Array<f32> = npy::read(&dir.join(&e.dir).join("waypoints.npy")).unwrap();
    assert_eq!(wp.shape, vec![t, HORIZON, 2]);
    let mut index = Index::new(3, vec!["train-rough".into()]);
    index.drives.push(e);
    index.write(&dir).unwrap();
    assert!(dir.join("index.json").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_drive_that_goes_on_to_the_flag_extends_the_ordinary_drive() {
    let w = world("train-rough");
    let expert = Expert::new(&w, ExpertConfig::default());
    let short = run_drive(&w, &expert, 3, 1).unwrap().unwrap();
    let long = drive::run_drive_to(&w, &expert, 3, 1, Some(0.3))
        .unwrap()
        .unwrap();
    assert!(long.reached && long.failure.is_none(), "{:?}", long.failure);
    // The same drive up to the tolerance, then frames inside it, ending within 0.3 m.
    let t = short.poses.len();
    assert!(
        long.poses.len() > t,
        "{} frames, {t} before",
        long.poses.len()
    );
    assert_eq!(long.poses[..t], short.poses[..]);
    let g = long.spec.goal;
    let inside = |p: &[f32; 3]| (p[0] as f64 - g[0]).hypot(p[1] as f64 - g[1]);
    let tol = short.spec.goal_tolerance_m;
    assert!(long.poses[t..].iter().all(|p| inside(p) <= tol + 0.2));
    assert_eq!(long.spec.goal_tolerance_m, 0.3);
    // A radius that is not a positive number of metres is refused by name.
    for bad in [0.0, -1.0, f64::NAN] {
        let e = drive::run_drive_to(&w, &expert, 3, 1, Some(bad)).unwrap_err();
        assert!(e.to_string().contains("end radius"), "{e}");
    }
}
