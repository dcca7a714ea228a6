//! Energies and samples.
//!
//! * kinetic energy: translational `sum 1/2 m v^2` and rotational `sum 1/2 I w^2` [J];
//! * elastic energy stored in contacts: `sum 1/2 k_n delta^2 + 1/2 k_t |xi|^2` [J];
//! * potential energy in uniform gravity: `-sum m g . x` [J] (zero at the origin; x unwrapped
//!   on periodic axes, `Particles::unwrapped`);
//! * dissipated energy so far, normal dashpot and tangential dashpot plus Coulomb slip [J].
//!
//! `total = kinetic + elastic + potential`; `total + dissipated` is conserved up to the
//! integration error of the scheme. Sums run over fixed chunks and then in chunk order, so they
//! are bit-identical for any thread count.

use serde::Serialize;

/// One diagnostics sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default, serde::Deserialize)]
pub struct Sample {
    /// Step counter.
    pub step: u64,
    /// Simulated time [s].
    pub time: f64,
    /// Translational kinetic energy [J].
    pub kinetic_translational: f64,
    /// Rotational kinetic energy [J].
    pub kinetic_rotational: f64,
    /// Elastic energy in contact springs [J].
    pub elastic: f64,
    /// Gravitational potential energy [J].
    pub potential: f64,
    /// Energy dissipated so far by normal dashpots [J].
    pub dissipated_normal: f64,
    /// Energy dissipated so far by tangential dashpots and friction [J].
    pub dissipated_tangential: f64,
    /// Open particle-particle contacts.
    pub particle_contacts: u64,
    /// Open particle-wall contacts.
    pub wall_contacts: u64,
}

impl Sample {
    /// Kinetic energy, translational plus rotational [J].
    pub fn kinetic(&self) -> f64 {
        self.kinetic_translational + self.kinetic_rotational
    }
    /// Mechanical energy: kinetic + elastic + potential [J].
    pub fn total(&self) -> f64 {
        self.kinetic() + self.elastic + self.potential
    }
    /// Energy dissipated so far [J].
    pub fn dissipated(&self) -> f64 {
        self.dissipated_normal + self.dissipated_tangential
    }
    /// Number of open contacts.
    pub fn contacts(&self) -> u64 {
        self.particle_contacts + self.wall_contacts
    }
}
