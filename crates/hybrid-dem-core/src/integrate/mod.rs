//! Time integration schemes.
//!
//! * [`soft`] - the classic soft-sphere scheme: velocity Verlet over all particles with
//!   `dt = t_coll / dt_factor` (the paper's baseline, dt_factor = 10).

pub mod soft;

use serde::{Deserialize, Serialize};

/// Which collision integration scheme advances the particles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scheme {
    /// Classic soft sphere: velocity Verlet, `dt = t_coll / dt_factor`.
    Soft,
}

impl Scheme {
    pub fn parse(name: &str) -> crate::Result<Self> {
        match name {
            "soft" => Ok(Scheme::Soft),
            _ => Err(crate::Error::config(
                "scheme",
                format!("{name:?}"),
                "valid schemes are \"soft\"",
            )),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Scheme::Soft => "soft",
        }
    }
}
