//! Time integration schemes.
//!
//! * [`soft`] - the classic soft-sphere scheme: velocity Verlet over all particles with
//!   `dt = t_coll / dt_factor` (the paper's baseline, dt_factor = 10);
//! * [`hybrid`] - the hybrid scheme of Buist et al.: `dt = t_coll`, binary collisions solved
//!   analytically, multi-body clusters in `n_sub` soft-sphere sub-steps.

pub mod hybrid;
pub mod soft;

use serde::{Deserialize, Serialize};

/// Which collision integration scheme advances the particles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scheme {
    /// Classic soft sphere: velocity Verlet, `dt = t_coll / dt_factor`.
    Soft,
    /// Hybrid soft/hard sphere: `dt = t_coll`, analytic binaries, soft clusters.
    Hybrid,
}

impl Scheme {
    pub fn parse(name: &str) -> crate::Result<Self> {
        match name {
            "soft" => Ok(Scheme::Soft),
            "hybrid" => Ok(Scheme::Hybrid),
            _ => Err(crate::Error::config(
                "scheme",
                format!("{name:?}"),
                "valid schemes are \"hybrid\" and \"soft\"",
            )),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Scheme::Soft => "soft",
            Scheme::Hybrid => "hybrid",
        }
    }
}
