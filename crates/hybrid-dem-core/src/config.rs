//! Case files: TOML with the same keys as the Python keywords, validated in one place.
//!
//! ```toml
//! [bounding_box]          # the paper's case (spec section 9); every key optional
//! n = 4000                # particles [-]
//! solids_fraction = 0.4   # [-], (0, 0.6]
//! restitution = 1.0       # [-], (0, 1]
//! stiffness = 2e4         # k_n [N/m]
//! diameter = 3e-3         # [m]
//! density = 2500.0        # [kg/m^3]
//! max_velocity = 0.15     # [m/s]
//! seed = 1
//! friction = 0.0          # [-]
//! periodic = [false, false, false]
//! equilibration_sweeps = 1000
//!
//! [run]                   # every key optional
//! scheme = "hybrid"      # or "soft"
//! dt_factor = 10.0        # soft-sphere steps per collision time [-], > pi/2 (more for e < 1)
//! end_time = 0.1          # [s]
//! sample_every = 5e-4     # [s]; default end_time / 200
//! gravity = [0.0, 0.0, 0.0]  # [m/s^2]
//! threads = 2             # default: all cores
//! vtk_every = 0.01        # [s]; default: no VTK output
//! n_sub = 10              # hybrid: sub-steps per step in multi-body clusters [-]
//! lammps_data = "bed.data"  # particles from a LAMMPS data file instead of the generated box
//! ```
//!
//! Unknown keys and wrong types are refused with the key path (serde `deny_unknown_fields`).

use crate::error::{check, Error, Result};
use crate::integrate::Scheme;
use crate::setup::BoundingBox;
use crate::simulation::SimulationParams;
use crate::vec3::Vec3;
use serde::{Deserialize, Serialize};

/// Run settings of a case file (`[run]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub scheme: Scheme,
    /// Soft-sphere steps per collision time [-]; the soft sphere needs more than
    /// `accuracy::min_steps_per_collision` (pi / 2 at e = 1, more for damped contacts).
    pub dt_factor: f64,
    /// Simulated time to reach [s].
    pub end_time: f64,
    /// Sampling period of the diagnostics [s]; `None` = end_time / 200.
    pub sample_every: Option<f64>,
    /// Uniform gravity [m/s^2].
    pub gravity: Vec3,
    /// Worker threads; `None` = all cores.
    pub threads: Option<usize>,
    /// Verlet-list skin [m]; `None` = 0.1 mean diameter.
    pub skin: Option<f64>,
    /// Period of VTK particle output [s]; `None` = none.
    pub vtk_every: Option<f64>,
    /// Hybrid: soft-sphere sub-steps per step in multi-body clusters [-], >= 2 (more for
    /// strongly damped contacts, see `accuracy::min_steps_per_collision`).
    pub n_sub: usize,
    /// Neighbour-list builds between spatial re-sorts of the particle storage (0 = never);
    /// `None` = every 10 builds from 16384 particles on (see `SimulationParams::sort_every`).
    pub sort_every: Option<u64>,
    /// Particles (positions, velocities, angular velocities, diameters, densities and the box)
    /// from a LAMMPS data file (`atom_style sphere`, SI units) instead of the generated box,
    /// with `[bounding_box]`'s material (stiffness, restitution, friction, periodic axes); a
    /// path relative to the case file. `None` = the generated box.
    pub lammps_data: Option<String>,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            scheme: Scheme::Hybrid,
            dt_factor: 10.0,
            end_time: 0.1,
            sample_every: None,
            gravity: [0.0; 3],
            threads: None,
            skin: None,
            vtk_every: None,
            n_sub: crate::integrate::hybrid::DEFAULT_N_SUB,
            sort_every: None,
            lammps_data: None,
        }
    }
}

impl RunConfig {
    pub fn validate(&self) -> Result<()> {
        check("end_time", self.end_time).positive("s")?;
        check("dt_factor", self.dt_factor).finite()?;
        if let Some(s) = self.sample_every {
            check("sample_every", s).positive("s")?;
        }
        if let Some(s) = self.vtk_every {
            check("vtk_every", s).positive("s")?;
        }
        if let Some(s) = self.skin {
            check("skin", s).positive("m")?;
        }
        if self.threads == Some(0) {
            return Err(Error::config("threads", 0, "must be >= 1"));
        }
        for (k, &g) in self.gravity.iter().enumerate() {
            check(&format!("gravity[{k}]"), g).finite()?;
        }
        Ok(())
    }
}

/// A whole case file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct CaseFile {
    pub bounding_box: BoundingBox,
    pub run: RunConfig,
}

impl CaseFile {
    /// Parses and validates TOML text; `origin` names the source in messages (a file: its
    /// lines are named too).
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        Self::parse(text, origin, true)
    }

    /// As [`CaseFile::from_toml`] for TOML made from settings that were not a file (a command
    /// line, a dict): messages name the setting and `origin`, not the lines of the made text.
    pub fn from_generated_toml(text: &str, origin: &str) -> Result<Self> {
        Self::parse(text, origin, false)
    }

    fn parse(text: &str, origin: &str, file: bool) -> Result<Self> {
        let case: CaseFile =
            toml::from_str(text).map_err(|e| toml_error(&e, text, origin, file))?;
        case.validate()?;
        Ok(case)
    }

    pub fn validate(&self) -> Result<()> {
        self.bounding_box.validate()?;
        self.run.validate()?;
        self.params().validate()
    }

    /// The cautions a simulation of this case will give that the case alone decides (the
    /// restitution its steps integrate; see `accuracy`), so that validating a case file shows
    /// them before any run. Empty for an invalid case.
    pub fn warnings(&self) -> Vec<String> {
        let params = self.params();
        match crate::contact::ContactLaw::new(params.stiffness, params.restitution, params.friction)
        {
            Ok(law) => crate::simulation::restitution_warning(&params, &law)
                .into_iter()
                .collect(),
            Err(_) => Vec::new(),
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a case serialises")
    }

    /// The simulation parameters this case asks for.
    pub fn params(&self) -> SimulationParams {
        SimulationParams {
            stiffness: self.bounding_box.stiffness,
            restitution: self.bounding_box.restitution,
            friction: self.bounding_box.friction,
            gravity: self.run.gravity,
            scheme: self.run.scheme,
            dt_factor: self.run.dt_factor,
            skin: self.run.skin,
            threads: self.run.threads,
            n_sub: self.run.n_sub,
            sort_every: self.run.sort_every,
        }
    }
}

/// The error of TOML that does not parse into a case. At a `key = value` line it names the
/// key as the parameter, with its value and the reason in plain words (serde names the Rust
/// types it expected: `usize` is "a whole number >= 0" to a user); elsewhere (a syntax error, a
/// table) the source and the line.
fn toml_error(e: &toml::de::Error, text: &str, origin: &str, file: bool) -> Error {
    let mut reason = e.message().trim().to_string();
    for (rust, plain) in [
        ("expected usize", "expected a whole number >= 0"),
        ("expected u64", "expected a whole number >= 0"),
        ("expected u32", "expected a whole number >= 0"),
        ("expected u8", "expected a whole number from 0 to 255"),
        ("expected f64", "expected a number"),
    ] {
        reason = reason.replace(rust, plain);
    }
    let Some(span) = e.span() else {
        return Error::config("case file", origin, reason);
    };
    let line_no = text[..span.start.min(text.len())].matches('\n').count() + 1;
    let line = text.lines().nth(line_no - 1).unwrap_or("").trim();
    let setting = line.split_once('=').and_then(|(k, v)| {
        let (k, v) = (k.trim(), v.trim());
        let bare = !k.is_empty()
            && k.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.');
        (bare && !v.is_empty()).then_some((k, v))
    });
    match (setting, file) {
        (Some((key, value)), true) => {
            Error::config(key, value, format!("line {line_no} of {origin}: {reason}"))
        }
        (Some((key, value)), false) => Error::config(key, value, format!("{reason} ({origin})")),
        (None, _) => Error::config(
            "case file",
            origin,
            format!("line {line_no}: `{line}`: {reason}"),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_case_tells_the_restitution_caution_of_its_steps() {
        assert!(CaseFile::from_toml("", "default")
            .unwrap()
            .warnings()
            .is_empty());
        let damped = "[bounding_box]\nrestitution = 0.01\n[run]\nscheme = \"soft\"\n";
        let w = CaseFile::from_toml(damped, "damped").unwrap().warnings();
        assert_eq!(w.len(), 1);
        assert!(
            w[0].starts_with("dt_factor = 10 ") && w[0].contains("dt_factor >= "),
            "{w:?}"
        );
    }

    #[test]
    fn defaults_are_the_paper_case() {
        let c = CaseFile::from_toml("", "empty").unwrap();
        assert_eq!(c.bounding_box.n, 4000);
        assert_eq!(c.run.end_time, 0.1);
        let back = CaseFile::from_toml(&c.to_toml(), "round trip").unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn settings_of_the_wrong_type_name_the_setting_in_plain_words() {
        let e = CaseFile::from_toml("[bounding_box]\nn = -5\n", "x.toml").unwrap_err();
        assert_eq!(
            e.to_string(),
            "invalid n = -5: line 2 of x.toml: invalid value: integer `-5`, expected a whole \
             number >= 0"
        );
        let e =
            CaseFile::from_generated_toml("[run]\nthreads = 1.5\n", "command line").unwrap_err();
        assert_eq!(
            e.to_string(),
            "invalid threads = 1.5: invalid type: floating point `1.5`, expected a whole number \
             >= 0 (command line)"
        );
        match CaseFile::from_toml("[run]\nend_time = 'soon'\n", "x.toml").unwrap_err() {
            Error::Config {
                parameter, value, ..
            } => assert_eq!((parameter.as_str(), value.as_str()), ("end_time", "'soon'")),
            other => panic!("{other}"),
        }
        // Not at a setting: the source and the line.
        let e = CaseFile::from_toml("[bounding_box\n", "x.toml").unwrap_err();
        assert!(
            e.to_string()
                .starts_with("invalid case file = x.toml: line 1: `[bounding_box`"),
            "{e}"
        );
    }

    #[test]
    fn unknown_keys_and_bad_values_are_refused() {
        let e = CaseFile::from_toml("[bounding_box]\nnn = 3\n", "x.toml").unwrap_err();
        assert!(e.to_string().contains("nn"), "{e}");
        let e = CaseFile::from_toml("[run]\nend_time = -1.0\n", "x.toml").unwrap_err();
        assert!(e.to_string().contains("end_time"), "{e}");
        let e = CaseFile::from_toml("[bounding_box]\nrestitution = 1.5\n", "x.toml").unwrap_err();
        assert!(
            e.to_string().contains("restitution") && e.to_string().contains("(0, 1]"),
            "{e}"
        );
        let e = CaseFile::from_toml("[run]\nscheme = \"fast\"\n", "x.toml").unwrap_err();
        assert!(e.to_string().contains("scheme"), "{e}");
    }
}
