//! Rover autonomy.
//!
//! Pure cores, callable without Zenoh, files or clocks:
//! - [`world`]: simulated terrain, hazards, rover body, controller, ground-truth safety check.
//! - [`sensors`]: egocentric RGB camera and range sensor -> 2.5D elevation map.
//! - [`risk`]: System 2, traversability cost, CVaR, safe set, `c_risk` of a trajectory.
//! - [`diffusion`]: DDPM schedule and sampler over a [`diffusion::NoisePredictor`].
//! - [`guidance`]: vanilla, classifier, filter and projection (Algorithm 1) sampling.
//! - [`constraint`]: the seam between System 2 and the sampler.
//!
//! On top: the command handling, journal and telemetry of the rover process
//! ([`commanding`], [`journal`]).

pub mod autonomy;
pub mod commanding;
pub mod constraint;
pub mod diffusion;
pub mod evaluation;
pub mod executive;
pub mod expert;
pub mod frame;
pub mod guidance;
pub mod journal;
pub mod logging;
pub mod net;
pub mod policy;
pub mod process;
pub mod risk;
pub mod sensors;
pub mod world;
