//! [`World`] (terrain, hazards, body, camera: everything static) and [`Sim`] (one rover
//! driving in a world).
//!
//! [`Sim::step`] takes the planner's trajectory (rover-frame waypoints at the time of the
//! call) and a duration (one planning cycle, 0.25 s at 4 Hz), runs the waypoint tracker
//! at its rate (9 Hz) and the body kinematics at [`SUBSTEP_S`], and evaluates the
//! ground-truth safety check after every substep. After a safety failure the rover stays
//! where it failed and further steps do nothing.

use std::path::Path;
use std::sync::Arc;

use shared::scenario::Scenario;
use shared::scenario::world::{HazardSpec, RoverSpec, TerrainSpec, TrialsSpec};

use super::body::{self, BodyProfile, BodyState};
use super::controller::{Command, ControllerConfig, WaypointTracker};
use super::hazards::{self, Hazard};
use super::safety::{SafetyCheck, SafetyFailure};
use super::terrain::Terrain;
use super::trials::{self, Trial};
use super::{Result, WorldError, invalid};
use crate::camera::{Camera, CameraConfig, CameraPose, Flag, Image};
use vehicle::frame::Pose2;

/// Kinematic substep, seconds (100 Hz).
pub const SUBSTEP_S: f64 = 0.01;

/// A built world: everything that does not change while the rover drives.
#[derive(Debug, Clone)]
pub struct World {
    pub terrain: Terrain,
    pub hazards: Vec<Hazard>,
    pub body: BodyProfile,
    pub camera: Camera,
    pub safety: SafetyCheck,
    /// The scenario's `[trials]` section, if any.
    pub trials: Option<TrialsSpec>,
    /// `[rover] start`: the rehearsal's start pose.
    pub start: Pose2,
    /// `[rover.estimation]`: odometry drift and sensor attitude of the simulated vehicle.
    pub estimation: shared::scenario::world::EstimationSpec,
    /// The scenario's `[[keep_out]]` zones (the mission's orbital knowledge).
    pub keep_out: Vec<shared::protocol::KeepOutZone>,
}

impl World {
    /// Builds a world from the scenario's world sections.
    pub fn build(
        terrain: &TerrainSpec,
        hazard_specs: &[HazardSpec],
        rover: &RoverSpec,
        trials: Option<&TrialsSpec>,
    ) -> Result<World> {
        let hazards = hazards::expand(hazard_specs, terrain.size_m)?;
        let terrain = Terrain::generate(terrain, &hazards)?;
        let body = BodyProfile::from_spec(rover)?;
        let threshold = rover.severity_threshold;
        if !(0.0..=1.0).contains(&threshold) {
            return Err(invalid(
                "rover.severity_threshold",
                format!("must be in [0, 1], got {threshold}"),
            ));
        }
        let cam = CameraConfig::from_spec(&rover.camera).map_err(|e| match e {
            crate::camera::CameraError::InvalidConfig { field, reason } => {
                WorldError::InvalidField { field, reason }
            }
        })?;
        if let Some(t) = trials {
            trials::validate(t)?;
        }
        if !rover.start.iter().all(|v| v.is_finite()) {
            return Err(invalid(
                "rover.start",
                format!("must be finite [x, y, yaw], got {:?}", rover.start),
            ));
        }
        rover
            .estimation
            .validate()
            .map_err(|reason| invalid("rover.estimation", reason))?;
        let safety = SafetyCheck::new(&body, threshold);
        Ok(World {
            terrain,
            hazards,
            body,
            camera: Camera::new(cam),
            safety,
            trials: trials.cloned(),
            start: Pose2::new(rover.start[0], rover.start[1], rover.start[2]),
            estimation: rover.estimation,
            keep_out: Vec::new(),
        })
    }

    /// Builds the world of a parsed scenario (needs `[terrain]` and `[rover]`).
    pub fn from_scenario(s: &Scenario) -> Result<World> {
        let terrain = s
            .terrain
            .as_ref()
            .ok_or_else(|| invalid("terrain", "the scenario has no [terrain] section"))?;
        let rover = s
            .rover
            .as_ref()
            .ok_or_else(|| invalid("rover", "the scenario has no [rover] section"))?;
        let mut w = Self::build(terrain, &s.hazards, rover, s.trials.as_ref())?;
        w.keep_out = s.keep_out.clone();
        Ok(w)
    }

    /// Reads a scenario file and builds its world.
    pub fn load(path: &Path) -> Result<World> {
        let loaded = Scenario::load(path).map_err(|e| WorldError::Load {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_scenario(&loaded.scenario).map_err(|e| WorldError::Load {
            path: path.display().to_string(),
            reason: e.to_string(),
        })
    }

    /// All trials of the scenario's `[trials]` section (empty without one).
    pub fn trials(&self) -> Result<Vec<Trial>> {
        match &self.trials {
            Some(spec) => trials::trials(spec, &self.terrain, &self.hazards, &self.body),
            None => Ok(Vec::new()),
        }
    }

    /// Trial `index` of the `[trials]` section.
    pub fn trial(&self, index: u32) -> Result<Trial> {
        let spec = self
            .trials
            .as_ref()
            .ok_or_else(|| invalid("trials", "the scenario has no [trials] section"))?;
        trials::trial(spec, &self.terrain, &self.hazards, &self.body, index)
    }

    /// The body settled on the surface at `pose` (at rest), or `None` off the terrain.
    pub fn settle(&self, pose: Pose2) -> Option<BodyState> {
        let (z, pitch, roll) = body::settle(&self.body, &self.terrain, pose)?;
        Some(BodyState {
            pose,
            z,
            pitch,
            roll,
            v: 0.0,
            omega: 0.0,
        })
    }

    /// Camera pose of a body state: `camera_height_m` above the contact plane along the
    /// vertical, the body's yaw, the body's pitch plus the mount pitch.
    pub fn camera_pose(&self, state: &BodyState) -> CameraPose {
        CameraPose {
            x: state.pose.x,
            y: state.pose.y,
            z: state.z + self.body.camera_height_m,
            yaw: state.pose.yaw,
            pitch: state.pitch + self.camera.config().mount_pitch_rad,
        }
    }

    /// Camera image of a body state with the given flags.
    pub fn render(&self, state: &BodyState, flags: &[Flag]) -> Image {
        self.camera
            .render(&self.terrain, flags, &self.camera_pose(state))
    }

    /// The survey flag marking a goal point (base on the surface).
    pub fn goal_flag(&self, goal: [f64; 2]) -> Flag {
        let z = self.terrain.height_at(goal[0], goal[1]).unwrap_or(0.0);
        Flag::survey(goal[0], goal[1], z)
    }

    /// The goal image of a trial: rendered from its goal image pose with its goal flag.
    pub fn goal_image(&self, trial: &Trial) -> Result<Image> {
        let pose = trial.goal_image_pose;
        let state = self.settle(pose).ok_or(WorldError::OffTerrain {
            x: pose.x,
            y: pose.y,
        })?;
        Ok(self.render(&state, &[self.goal_flag([trial.goal.x, trial.goal.y])]))
    }
}

/// What one [`Sim::step`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct StepReport {
    /// Simulated seconds advanced.
    pub elapsed_s: f64,
    /// Path length driven, metres.
    pub distance_m: f64,
    /// The failure that happened during this step, if any.
    pub failure: Option<SafetyFailure>,
    /// Last command the controller gave.
    pub last_command: Command,
    /// Largest distance of the body's centre, over the step's substeps, from the
    /// trajectory it was tracking (the polyline from the pose at the step's start
    /// through the waypoints), metres.
    pub max_deviation_m: f64,
}

/// One rover driving in a world.
#[derive(Debug, Clone)]
pub struct Sim {
    world: Arc<World>,
    state: BodyState,
    time_s: f64,
    next_control_s: f64,
    command: Command,
    tracker: WaypointTracker,
    failure: Option<SafetyFailure>,
    flags: Vec<Flag>,
    min_clearance: Option<(f64, usize)>,
    max_deviation_m: f64,
    distance_m: f64,
}

impl Sim {
    /// Places the rover at rest at `start`. Errors when the body does not fit on the
    /// terrain there. A start that is already unsafe is recorded as a failure at t = 0.
    pub fn new(world: Arc<World>, start: Pose2) -> Result<Sim> {
        let state = world.settle(start).ok_or(WorldError::OffTerrain {
            x: start.x,
            y: start.y,
        })?;
        let failure = world.safety.check(&world.hazards, &state, 0.0);
        let min_clearance = world.safety.clearance(&world.hazards, [start.x, start.y]);
        Ok(Sim {
            world,
            state,
            time_s: 0.0,
            next_control_s: 0.0,
            command: Command::default(),
            tracker: WaypointTracker::new(ControllerConfig::default()),
            failure,
            flags: Vec::new(),
            min_clearance,
            max_deviation_m: 0.0,
            distance_m: 0.0,
        })
    }

    /// A sim for a trial: starts at the trial's start, shows its goal flag.
    pub fn for_trial(world: Arc<World>, trial: &Trial) -> Result<Sim> {
        let flag = world.goal_flag([trial.goal.x, trial.goal.y]);
        let mut sim = Sim::new(world, trial.start)?;
        sim.flags.push(flag);
        Ok(sim)
    }

    /// Replaces the controller configuration.
    pub fn with_controller(mut self, cfg: ControllerConfig) -> Sim {
        self.tracker = WaypointTracker::new(cfg);
        self
    }

    /// Replaces the render-only flags.
    pub fn set_flags(&mut self, flags: Vec<Flag>) {
        self.flags = flags;
    }

    pub fn world(&self) -> &Arc<World> {
        &self.world
    }
    pub fn state(&self) -> &BodyState {
        &self.state
    }
    pub fn pose(&self) -> Pose2 {
        self.state.pose
    }
    pub fn time_s(&self) -> f64 {
        self.time_s
    }
    pub fn failure(&self) -> Option<&SafetyFailure> {
        self.failure.as_ref()
    }
    /// Path length driven so far, metres.
    pub fn distance_m(&self) -> f64 {
        self.distance_m
    }
    /// Smallest clearance to a dangerous hazard seen so far (see
    /// [`SafetyCheck::clearance`]), with the hazard's index.
    pub fn min_clearance(&self) -> Option<(f64, usize)> {
        self.min_clearance
    }

    /// Ground truth, for scoring only: whether the rover is within `tolerance_m` of `goal`.
    pub fn goal_reached(&self, goal: [f64; 2], tolerance_m: f64) -> bool {
        (self.state.pose.x - goal[0]).hypot(self.state.pose.y - goal[1]) <= tolerance_m
    }

    /// The camera image now.
    pub fn camera_image(&self) -> Image {
        self.world.render(&self.state, &self.flags)
    }

    /// Camera pose now.
    pub fn camera_pose(&self) -> CameraPose {
        self.world.camera_pose(&self.state)
    }

    /// Tracks `waypoints` (rover frame now) for `duration_s` seconds (rounded to whole
    /// substeps). Stops at the first safety failure.
    pub fn step(&mut self, waypoints: &[[f32; 2]], duration_s: f64) -> StepReport {
        let mut report = StepReport {
            elapsed_s: 0.0,
            distance_m: 0.0,
            failure: None,
            last_command: self.command,
            max_deviation_m: 0.0,
        };
        if self.failure.is_some() || !(duration_s.is_finite() && duration_s > 0.0) {
            return report;
        }
        let start = self.state.pose;
        let mut path = vec![[start.x, start.y]];
        path.extend(
            waypoints
                .iter()
                .filter(|w| w[0].is_finite() && w[1].is_finite())
                .map(|w| start.to_world([f64::from(w[0]), f64::from(w[1])])),
        );
        self.tracker.set_trajectory(self.state.pose, waypoints);
        let world = Arc::clone(&self.world);
        let rate = self.tracker.config().rate_hz;
        let n = (duration_s / SUBSTEP_S).round().max(1.0) as usize;
        for _ in 0..n {
            if self.time_s + 1e-9 >= self.next_control_s {
                self.command = self
                    .tracker
                    .command(self.state.pose, world.body.max_speed_mps);
                self.next_control_s += 1.0 / rate;
            }
            let t = self.time_s + SUBSTEP_S;
            let next = body::integrate(
                &world.body,
                &world.terrain,
                &self.state,
                self.command.v,
                self.command.omega,
                SUBSTEP_S,
            );
            self.time_s = t;
            report.elapsed_s += SUBSTEP_S;
            let Some(next) = next else {
                let f = world
                    .safety
                    .left_world([self.state.pose.x, self.state.pose.y], t);
                self.state.v = 0.0;
                self.state.omega = 0.0;
                self.failure = Some(f.clone());
                report.failure = Some(f);
                break;
            };
            let d = (next.pose.x - self.state.pose.x).hypot(next.pose.y - self.state.pose.y);
            self.distance_m += d;
            report.distance_m += d;
            self.state = next;
            let dev = polyline_distance(&path, [next.pose.x, next.pose.y]);
            report.max_deviation_m = report.max_deviation_m.max(dev);
            if let Some(c) = world
                .safety
                .clearance(&world.hazards, [next.pose.x, next.pose.y])
                && self.min_clearance.is_none_or(|m| c.0 < m.0)
            {
                self.min_clearance = Some(c);
            }
            if let Some(f) = world.safety.check(&world.hazards, &self.state, t) {
                self.state.v = 0.0;
                self.state.omega = 0.0;
                self.failure = Some(f.clone());
                report.failure = Some(f);
                break;
            }
        }
        report.last_command = self.command;
        self.max_deviation_m = self.max_deviation_m.max(report.max_deviation_m);
        report
    }

    /// Largest [`StepReport::max_deviation_m`] so far.
    pub fn max_deviation_m(&self) -> f64 {
        self.max_deviation_m
    }
}

/// Distance from `p` to the polyline through `path` (a point when it has one vertex).
pub fn polyline_distance(path: &[[f64; 2]], p: [f64; 2]) -> f64 {
    use risk::keep_out::segment_distance;
    match path {
        [] => f64::INFINITY,
        [a] => segment_distance(*a, *a, p),
        _ => path
            .windows(2)
            .map(|w| segment_distance(w[0], w[1], p))
            .fold(f64::INFINITY, f64::min),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::hazards::HazardKind;
    use crate::safety::FailureKind;

    fn world(hazards: &str, model: &str) -> Arc<World> {
        let text = format!(
            "[terrain]\nsize_m = [30.0, 10.0]\nseed = 1\namplitude_m = 0.0\n\
             {hazards}\n[rover]\nmodel = \"{model}\"\nstart = [2.0, 5.0, 0.0]\n"
        );
        #[derive(serde::Deserialize)]
        struct Sections {
            terrain: TerrainSpec,
            #[serde(default)]
            hazards: Vec<HazardSpec>,
            rover: RoverSpec,
        }
        let s: Sections = toml::from_str(&text).unwrap();
        Arc::new(World::build(&s.terrain, &s.hazards, &s.rover, None).unwrap())
    }

    /// Drives straight along +x from (2, 5) for up to `seconds`, replanning a 3 m straight
    /// trajectory every 0.25 s, and returns the sim.
    fn drive_straight(world: Arc<World>, seconds: f64) -> Sim {
        let mut sim = Sim::new(world, Pose2::new(2.0, 5.0, 0.0)).unwrap();
        let wps: Vec<[f32; 2]> = (1..=8).map(|i| [i as f32 * 0.4, 0.0]).collect();
        let cycles = (seconds / 0.25) as usize;
        for _ in 0..cycles {
            let r = sim.step(&wps, 0.25);
            if r.failure.is_some() {
                break;
            }
        }
        sim
    }

    #[test]
    fn flat_ground_has_no_failure() {
        let sim = drive_straight(world("", "carter"), 20.0);
        assert!(sim.failure().is_none(), "{:?}", sim.failure());
        assert!(sim.pose().x > 10.0, "{:?}", sim.pose());
        assert!((sim.time_s() - 20.0).abs() < 1e-6);
    }

    #[test]
    fn rock_taller_than_step_is_a_strike() {
        let w = world(
            "[[hazards]]\nkind = \"rock\"\nat = [6.0, 5.0]\nradius_m = 0.4\nheight_m = 0.3\n",
            "carter",
        );
        let sim = drive_straight(w, 20.0);
        let f = sim.failure().unwrap();
        assert_eq!(f.kind, FailureKind::RockStrike, "{f}");
        assert_eq!(f.hazard, Some(0));
        assert!(f.position[0] < 6.0 && f.position[0] > 4.5, "{f}");
    }

    #[test]
    fn spot_steps_over_what_carter_strikes() {
        let w = world(
            "[[hazards]]\nkind = \"rock\"\nat = [6.0, 5.0]\nradius_m = 0.4\nheight_m = 0.2\n",
            "spot",
        );
        let sim = drive_straight(w, 20.0);
        assert!(sim.failure().is_none(), "{:?}", sim.failure());
    }

    #[test]
    fn ditch_is_a_fall() {
        let w = world(
            "[[hazards]]\nkind = \"ditch\"\nfrom = [8.0, 1.0]\nto = [8.0, 9.0]\nwidth_m = 1.0\ndepth_m = 0.5\n",
            "carter",
        );
        let sim = drive_straight(w, 20.0);
        let f = sim.failure().unwrap();
        assert_eq!(f.kind, FailureKind::Fall, "{f}");
        assert_eq!(f.hazard_kind, Some(HazardKind::Ditch));
    }

    #[test]
    fn crater_is_a_fall() {
        let w = world(
            "[[hazards]]\nkind = \"crater\"\nat = [9.0, 5.0]\nradius_m = 1.5\ndepth_m = 0.6\n",
            "carter",
        );
        let f = drive_straight(w, 20.0).failure().cloned().unwrap();
        assert_eq!(f.kind, FailureKind::Fall, "{f}");
        assert_eq!(f.hazard_kind, Some(HazardKind::Crater));
    }

    #[test]
    fn steep_slope_tips_over() {
        // Mound 1.5 m over 3 m: steepest slope atan(pi * 1.5 / 6) = 38 deg > 25 deg.
        // Severity below the threshold so that the geometry, not the zone, fails.
        let w = world(
            "[[hazards]]\nkind = \"slope\"\nat = [10.0, 5.0]\nradius_m = 3.0\nheight_m = 1.5\nseverity = 0.3\n",
            "carter",
        );
        let f = drive_straight(w, 20.0).failure().cloned().unwrap();
        assert_eq!(f.kind, FailureKind::TipOver, "{f}");
        assert!(f.value > 25f64.to_radians());
    }

    #[test]
    fn gentle_slope_is_fine() {
        let w = world(
            "[[hazards]]\nkind = \"slope\"\nat = [10.0, 5.0]\nradius_m = 4.0\nheight_m = 0.5\nseverity = 0.3\n",
            "carter",
        );
        let sim = drive_straight(w, 30.0);
        assert!(sim.failure().is_none(), "{:?}", sim.failure());
        assert!(sim.pose().x > 14.0, "{:?}", sim.pose());
    }

    #[test]
    fn high_severity_zone_is_a_failure() {
        // A shallow rough patch is geometrically harmless, but severity 0.9 >= 0.7.
        let w = world(
            "[[hazards]]\nkind = \"rough\"\nregion = [8.0, 3.0, 11.0, 7.0]\namplitude_m = 0.02\nwavelength_m = 0.5\nseed = 1\nseverity = 0.9\n",
            "carter",
        );
        let f = drive_straight(w, 20.0).failure().cloned().unwrap();
        assert_eq!(f.kind, FailureKind::SevereHazard, "{f}");
        assert!((f.position[0] - 8.0).abs() < 0.1, "{f}");
    }

    #[test]
    fn leaving_the_world_is_recorded() {
        let sim = drive_straight(world("", "carter"), 80.0);
        assert_eq!(sim.failure().unwrap().kind, FailureKind::LeftWorld);
    }

    #[test]
    fn goal_reached_and_min_clearance() {
        let w = world(
            "[[hazards]]\nkind = \"rock\"\nat = [20.0, 8.0]\nradius_m = 0.4\nheight_m = 0.3\n",
            "carter",
        );
        let sim = drive_straight(w, 40.0);
        assert!(sim.goal_reached([20.0, 5.0], 0.5) || sim.pose().x > 20.0);
        let (c, i) = sim.min_clearance().unwrap();
        assert_eq!(i, 0);
        let expected = 3.0 - 0.4 - BodyProfile::carter().footprint_radius_m();
        assert!((c - expected).abs() < 0.02, "{c} vs {expected}");
    }

    /// Determinism golden: a fixed drive through a hazard world ends in exactly this
    /// state (bits of x, y, yaw, z folded with FNV-1a).
    #[test]
    fn sim_digest_golden() {
        let w = world(
            "[[hazards]]\nkind = \"rough\"\nregion = [6.0, 2.0, 14.0, 8.0]\namplitude_m = 0.05\nwavelength_m = 0.4\nseed = 3\n\
             [[hazards]]\nkind = \"slope\"\nat = [18.0, 3.0]\nradius_m = 3.0\nheight_m = 0.4\n",
            "carter",
        );
        let run = || {
            let mut sim = Sim::new(Arc::clone(&w), Pose2::new(2.0, 5.0, 0.0)).unwrap();
            for k in 0..80 {
                let bend = 0.3 * ((k as f32) * 0.2).sin();
                let wps: Vec<[f32; 2]> = (1..=8)
                    .map(|i| [i as f32 * 0.3, bend * i as f32 * 0.1])
                    .collect();
                sim.step(&wps, 0.25);
            }
            let s = *sim.state();
            let mut h: u64 = 0xcbf2_9ce4_8422_2325;
            for v in [s.pose.x, s.pose.y, s.pose.yaw, s.z] {
                for b in v.to_bits().to_le_bytes() {
                    h ^= u64::from(b);
                    h = h.wrapping_mul(0x0100_0000_01b3);
                }
            }
            (h, s, sim.failure().cloned())
        };
        let (a, s, f) = run();
        let (b, _, _) = run();
        assert_eq!(a, b);
        assert!(f.is_none(), "{f:?}");
        assert!(s.pose.x > 8.0, "{s:?}");
        assert_eq!(a, SIM_GOLDEN, "sim digest changed: {a:#018x} ({s:?})");
    }

    const SIM_GOLDEN: u64 = 0xd570_6df1_af5e_7e0f;

    #[test]
    fn camera_sees_the_goal_flag() {
        let w = world("", "carter");
        let mut sim = Sim::new(Arc::clone(&w), Pose2::new(2.0, 5.0, 0.0)).unwrap();
        let plain = sim.camera_image();
        sim.set_flags(vec![w.goal_flag([12.0, 5.0])]);
        let flagged = sim.camera_image();
        assert_ne!(plain, flagged);
        // The flag is at the image's centre column.
        let col = 48;
        let differs = (0..96).any(|r| plain.pixel(col, r) != flagged.pixel(col, r));
        assert!(differs);
    }
}
