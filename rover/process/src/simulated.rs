//! The simulated vehicle in the rover process (feature `sim`, on by default): the
//! scenario's world with the goals' survey flags standing in it, the [`SimVehicle`]
//! behind the autonomy's interfaces, its pose kept across rover restarts (the vehicle
//! does not jump back to its start when its software restarts), and the simulator's
//! ground-truth safety failure reported as a `sim_safety_failure` event (rehearsal only;
//! the autonomy never sees the truth).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use shared::protocol::EventKind;
use sim::{Sim, SimVehicle, SimVehicleConfig, World};
use vehicle::{Actuators, Image, Pose2, PoseEstimate, RangeScan, SensorError, Sensors};

use crate::process::HostVehicle;

/// The simulated rover of a scenario.
pub struct SimulatedRover {
    pub vehicle: SimVehicle,
    pose_file: Option<PathBuf>,
}

impl SimulatedRover {
    /// Builds the world of `scenario` and places the rover: at the pose kept in
    /// `pose_file` if there is one, else at `start`, else at the scenario's start.
    pub fn new(
        scenario: &Path,
        start: Option<[f64; 3]>,
        seed: u64,
        pose_file: Option<PathBuf>,
    ) -> anyhow::Result<Self> {
        let scen = |reason: String| anyhow::anyhow!("scenario {}: {reason}", scenario.display());
        let loaded = shared::scenario::Scenario::load(scenario).map_err(|e| scen(e.to_string()))?;
        let world =
            Arc::new(World::from_scenario(&loaded.scenario).map_err(|e| scen(format!("{e:#}")))?);
        let kept = pose_file.as_deref().and_then(read_pose);
        let start = match (kept, start) {
            (Some(p), _) => {
                tracing::info!(
                    "the simulated rover stands where it was before the restart: ({:.2}, {:.2}, {:.2})",
                    p.x,
                    p.y,
                    p.yaw
                );
                p
            }
            (None, Some(s)) => Pose2::new(s[0], s[1], s[2]),
            (None, None) => world.start,
        };
        let mut sim = Sim::new(world.clone(), start).map_err(|e| scen(format!("{e:#}")))?;
        // The survey flags of the scenario's goals stand in the world (the goal images
        // show them), so the camera sees them too.
        let mut flags = Vec::new();
        for op in &loaded.scenario.operations {
            let goals: Vec<&shared::scenario::operations::GoalSpec> = match op.action() {
                Ok(shared::scenario::operations::OpsAction::Goal(g)) => vec![g],
                Ok(shared::scenario::operations::OpsAction::Route(r)) => r.iter().collect(),
                _ => Vec::new(),
            };
            flags.extend(
                goals
                    .iter()
                    .filter_map(|g| g.flag)
                    .map(|f| world.goal_flag(f)),
            );
        }
        sim.set_flags(flags);
        let vehicle =
            SimVehicle::new(sim, SimVehicleConfig::for_world(&world, seed)).map_err(scen)?;
        Ok(Self { vehicle, pose_file })
    }
}

impl Sensors for SimulatedRover {
    fn pose_estimate(&mut self) -> Result<PoseEstimate, SensorError> {
        self.vehicle.pose_estimate()
    }
    fn camera_frame(&mut self) -> Result<Image, SensorError> {
        self.vehicle.camera_frame()
    }
    fn range_scan(&mut self) -> Result<RangeScan, SensorError> {
        self.vehicle.range_scan()
    }
}

impl Actuators for SimulatedRover {
    fn track(&mut self, trajectory: &[[f32; 2]], duration_s: f64) -> Result<(), SensorError> {
        self.vehicle.track(trajectory, duration_s)
    }
}

impl HostVehicle for SimulatedRover {
    fn take_fault(&mut self) -> Option<(EventKind, String)> {
        let f = self.vehicle.take_failure()?;
        Some((
            EventKind::SimSafetyFailure,
            format!(
                "simulator ground truth: {:?}{} at x {:.2} m, y {:.2} m (value {:.3}, limit {:.3})",
                f.kind,
                f.hazard_kind
                    .map(|k| format!(" ({k:?})"))
                    .unwrap_or_default(),
                f.position[0],
                f.position[1],
                f.value,
                f.limit
            ),
        ))
    }

    fn after_cycle(&mut self) {
        if let Some(path) = &self.pose_file {
            write_pose(path, self.vehicle.sim.pose());
        }
    }
}

/// The kept pose, if the file exists and holds one (a bad file is ignored with a warning:
/// it only belongs to the simulated world).
fn read_pose(path: &Path) -> Option<Pose2> {
    let text = std::fs::read_to_string(path).ok()?;
    match serde_json::from_str::<[f64; 3]>(&text) {
        Ok(p) if p.iter().all(|v| v.is_finite()) => Some(Pose2::new(p[0], p[1], p[2])),
        _ => {
            tracing::warn!("ignoring {}: not a pose [x, y, yaw]", path.display());
            None
        }
    }
}

fn write_pose(path: &Path, p: Pose2) {
    let tmp = path.with_extension("tmp");
    let text = format!("[{}, {}, {}]", p.x, p.y, p.yaw);
    if std::fs::write(&tmp, text)
        .and_then(|()| std::fs::rename(&tmp, path))
        .is_err()
    {
        tracing::warn!("cannot keep the simulated pose in {}", path.display());
    }
}
