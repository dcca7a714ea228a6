//! # hybrid-dem-core
//!
//! The engine of hybrid-dem: a Discrete Element Method for granular flows of spheres with the
//! linear spring-dashpot contact law, and the collision integration schemes of Buist, Seelen,
//! Deen, Padding & Kuipers ("Novel efficient hybrid-DEM collision integration scheme", CFD2017;
//! Chem. Eng. Sci. 153 (2016) 363). Pure Rust, no Python; parallel with rayon (feature
//! `parallel`, on by default) with results bit-identical for any thread count.
//!
//! ## Units
//! SI throughout, `f64`, no internal rescaling.
//!
//! | quantity | unit |
//! |---|---|
//! | length, position, radius, overlap, skin | m |
//! | time, time step, collision time | s |
//! | velocity | m/s |
//! | angular velocity | rad/s |
//! | mass | kg |
//! | density | kg/m^3 |
//! | stiffness k_n, k_t | N/m |
//! | dashpot coefficient eta | N s/m |
//! | force | N |
//! | torque | N m |
//! | energy | J |
//! | restitution e, friction mu, solids fraction phi, dt_factor | dimensionless |
//!
//! ## Module map
//! * [`vec3`] - `[f64; 3]` arithmetic;
//! * [`contact`] - the LSD law: restitution to damping, collision time, contact force (E1-E6, E29-E31);
//! * [`accuracy`] - the stable steps per collision time and the restitution that a step gives;
//! * [`domain`] - box with walls or periodic axes;
//! * [`state`] - particle arrays;
//! * [`neighbor`] - cell list, Verlet list with skin, brute-force oracle;
//! * [`integrate`] - the schemes ([`integrate::soft`]);
//! * [`collisions`] - collision events and their order (spec section 5);
//! * [`diagnostics`] - energies and samples;
//! * [`setup`] - initial packings and velocities, the paper's bounding-box case;
//! * [`config`] - case files (TOML) and their validation;
//! * [`simulation`] - owns the parts and advances them;
//! * [`alloc`] - an opt-in global allocator that puts large arrays on transparent huge pages.

pub mod accuracy;
pub mod alloc;
pub mod checkpoint;
pub mod collisions;
pub mod config;
pub mod contact;
pub mod diagnostics;
pub mod domain;
pub mod error;
pub mod integrate;
pub mod neighbor;
pub mod par;
pub mod setup;
pub mod simulation;
pub mod state;
pub mod timing;
pub mod vec3;

pub use collisions::CollisionStatistics;
pub use contact::ContactLaw;
pub use diagnostics::Sample;
pub use domain::Domain;
pub use error::{Error, Result};
pub use integrate::Scheme;
pub use simulation::{Simulation, SimulationParams};
pub use state::Particles;
pub use timing::Timings;
