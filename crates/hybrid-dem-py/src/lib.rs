//! Thin PyO3 bindings of `hybrid-dem-core`: array conversions, error mapping (in one place,
//! [`to_py_err`]) and GIL release around long runs. No physics and no validation here; the core
//! validates every input. The public Python API lives in `python/hybrid_dem`.

use hybrid_dem_core as core;
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Large arrays on transparent huge pages (see `hybrid_dem_core::alloc`); only the Rust side's
/// allocations, of which the particle arrays are the large ones.
#[global_allocator]
static ALLOCATOR: core::alloc::HugePageAlloc = core::alloc::HugePageAlloc;

/// Turns the huge-page advice for large arrays allocated from now on on or off; returns the
/// previous setting (see `hybrid_dem_core::alloc`).
#[pyfunction]
fn set_huge_pages(on: bool) -> bool {
    core::alloc::set_huge_pages(on)
}

/// Applies `HYBRID_DEM_HUGE_PAGES` (see `hybrid_dem_core::alloc::huge_pages_from_environment`):
/// None, or the message for a value it ignored.
#[pyfunction]
fn huge_pages_from_environment() -> Option<String> {
    core::alloc::huge_pages_from_environment().err()
}

/// Maps a core error onto the Python hierarchy of `hybrid_dem.errors`.
fn to_py_err(err: core::Error) -> PyErr {
    Python::attach(|py| {
        let class = match &err {
            core::Error::Config { .. } => "ConfigError",
            core::Error::Numerical { .. } => "NumericalError",
            core::Error::Io { .. } => "HybridDemError",
            core::Error::Checkpoint { .. } => "CheckpointError",
        };
        let build = || -> PyResult<PyErr> {
            let cls = py.import("hybrid_dem.errors")?.getattr(class)?;
            let inst = cls.call1((err.to_string(),))?;
            match &err {
                core::Error::Config {
                    parameter,
                    value,
                    expected,
                } => {
                    inst.setattr("parameter", parameter)?;
                    inst.setattr("value", value)?;
                    inst.setattr("expected", expected)?;
                }
                core::Error::Numerical {
                    step,
                    time,
                    particle,
                    position,
                    ..
                } => {
                    inst.setattr("step", step)?;
                    inst.setattr("time", time)?;
                    inst.setattr("particle", particle)?;
                    inst.setattr("position", position.to_vec())?;
                }
                core::Error::Io { .. } | core::Error::Checkpoint { .. } => {}
            }
            Ok(PyErr::from_value(inst))
        };
        build().unwrap_or_else(|e| e)
    })
}

fn config_err(parameter: &str, value: impl std::fmt::Display, expected: &str) -> PyErr {
    to_py_err(core::Error::config(parameter, value, expected))
}

/// (N, 3) float64 array -> Vec<[f64; 3]>, refusing any other shape.
fn vectors(name: &str, a: &PyReadonlyArrayDyn<f64>, n: Option<usize>) -> PyResult<Vec<[f64; 3]>> {
    let shape = a.shape();
    let ok = shape.len() == 2 && shape[1] == 3 && n.is_none_or(|n| shape[0] == n);
    if !ok {
        let want = n.map_or("(N, 3)".to_string(), |n| format!("({n}, 3)"));
        return Err(config_err(
            name,
            format!("an array of shape {shape:?}"),
            &format!("shape must be {want}"),
        ));
    }
    let v = a.as_array();
    Ok((0..shape[0])
        .map(|i| [v[[i, 0]], v[[i, 1]], v[[i, 2]]])
        .collect())
}

/// (N,) float64 array -> Vec<f64>.
fn scalars(name: &str, a: &PyReadonlyArrayDyn<f64>, n: usize) -> PyResult<Vec<f64>> {
    let shape = a.shape();
    if shape.len() != 1 || shape[0] != n {
        return Err(config_err(
            name,
            format!("an array of shape {shape:?}"),
            &format!("must be a number or an array of shape ({n},)"),
        ));
    }
    Ok(a.as_array().iter().copied().collect())
}

fn to_numpy<'py>(py: Python<'py>, v: &[[f64; 3]]) -> PyResult<Bound<'py, PyAny>> {
    let flat: Vec<f64> = v.iter().flatten().copied().collect();
    Ok(PyArray1::from_vec(py, flat)
        .reshape([v.len(), 3])?
        .into_any())
}

/// The engine's simulation object; wrapped by `hybrid_dem.Simulation`.
#[pyclass(module = "hybrid_dem._core")]
struct Simulation {
    inner: core::Simulation,
}

#[pymethods]
impl Simulation {
    /// Cautions about the input found at construction.
    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.inner.warnings().to_vec()
    }

    /// Writes a checkpoint atomically; `metadata` is stored verbatim (UTF-8 text).
    fn save(&self, py: Python<'_>, path: std::path::PathBuf, metadata: &str) -> PyResult<()> {
        let inner = &self.inner;
        py.detach(|| core::checkpoint::save(inner, metadata, &path))
            .map_err(to_py_err)
    }

    /// Reads a checkpoint: (simulation, metadata).
    #[staticmethod]
    #[pyo3(signature = (path, threads=None))]
    fn load(
        py: Python<'_>,
        path: std::path::PathBuf,
        threads: Option<usize>,
    ) -> PyResult<(Self, String)> {
        let (inner, meta) = py
            .detach(|| core::checkpoint::load(&path, threads))
            .map_err(to_py_err)?;
        Ok((Simulation { inner }, meta))
    }

    #[new]
    #[pyo3(signature = (positions, velocities, radius, density, stiffness, restitution, box_lengths,
                        periodic, friction, gravity, scheme, dt_factor, threads, skin, n_sub,
                        angular_velocities=None, sort_every=None))]
    fn new(
        py: Python<'_>,
        positions: PyReadonlyArrayDyn<f64>,
        velocities: PyReadonlyArrayDyn<f64>,
        radius: PyReadonlyArrayDyn<f64>,
        density: PyReadonlyArrayDyn<f64>,
        stiffness: f64,
        restitution: f64,
        box_lengths: Option<(f64, f64, f64)>,
        periodic: (bool, bool, bool),
        friction: f64,
        gravity: (f64, f64, f64),
        scheme: &str,
        dt_factor: f64,
        threads: Option<usize>,
        skin: Option<f64>,
        n_sub: i64,
        angular_velocities: Option<PyReadonlyArrayDyn<f64>>,
        sort_every: Option<i64>,
    ) -> PyResult<Self> {
        if n_sub < 1 {
            return Err(config_err("n_sub", n_sub, "must be >= 1"));
        }
        if let Some(k) = sort_every {
            if k < 0 {
                return Err(config_err(
                    "sort_every",
                    k,
                    "must be >= 0 neighbour-list builds (0 = never; None = automatic)",
                ));
            }
        }
        let x = vectors("positions", &positions, None)?;
        let n = x.len();
        let v = vectors("velocities", &velocities, Some(n))?;
        let r = scalars("radius", &radius, n)?;
        let rho = scalars("density", &density, n)?;
        let w = match &angular_velocities {
            Some(a) => Some(vectors("angular_velocities", a, Some(n))?),
            None => None,
        };
        if let Some(w) = &w {
            if let Some(i) = w.iter().position(|c| c.iter().any(|x| !x.is_finite())) {
                return Err(config_err(
                    &format!("angular_velocities[{i}]"),
                    format!("{:?}", w[i]),
                    "must be finite [rad/s]",
                ));
            }
        }
        let params = core::SimulationParams {
            stiffness,
            restitution,
            friction,
            gravity: [gravity.0, gravity.1, gravity.2],
            scheme: core::Scheme::parse(scheme).map_err(to_py_err)?,
            dt_factor,
            skin,
            threads,
            n_sub: n_sub as usize,
            sort_every: sort_every.map(|k| k as u64),
        };
        let domain = core::Domain::new(
            box_lengths.map(|b| [b.0, b.1, b.2]),
            [periodic.0, periodic.1, periodic.2],
        )
        .map_err(to_py_err)?;
        let inner = py
            .detach(|| {
                let mut p = core::Particles::new(x, v, r, rho)?;
                if let Some(w) = w {
                    p.angular_velocities = w;
                }
                core::Simulation::new(p, domain, &params)
            })
            .map_err(to_py_err)?;
        Ok(Simulation { inner })
    }

    /// Advances `n` steps with the GIL released, sampling every `sample_interval` steps.
    fn run_steps(&mut self, py: Python<'_>, n: u64, sample_interval: u64) -> PyResult<()> {
        let inner = &mut self.inner;
        py.detach(|| inner.run_steps(n, sample_interval))
            .map_err(to_py_err)
    }

    fn steps_until(&self, end_time: f64) -> PyResult<u64> {
        self.inner.steps_until(end_time).map_err(to_py_err)
    }

    fn sample_interval(&self, every: f64) -> PyResult<u64> {
        self.inner.sample_interval(every).map_err(to_py_err)
    }

    fn sample_now(&mut self) {
        self.inner.sample_now()
    }

    /// All samples so far as a dict of 1-D arrays.
    fn samples<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.inner.samples();
        let d = PyDict::new(py);
        let col = |f: &dyn Fn(&core::Sample) -> f64| -> Vec<f64> { s.iter().map(f).collect() };
        d.set_item(
            "step",
            PyArray1::from_vec(py, s.iter().map(|x| x.step).collect::<Vec<u64>>()),
        )?;
        d.set_item("time", PyArray1::from_vec(py, col(&|x| x.time)))?;
        d.set_item(
            "kinetic_translational",
            PyArray1::from_vec(py, col(&|x| x.kinetic_translational)),
        )?;
        d.set_item(
            "kinetic_rotational",
            PyArray1::from_vec(py, col(&|x| x.kinetic_rotational)),
        )?;
        d.set_item(
            "elastic_energy",
            PyArray1::from_vec(py, col(&|x| x.elastic)),
        )?;
        d.set_item(
            "potential_energy",
            PyArray1::from_vec(py, col(&|x| x.potential)),
        )?;
        d.set_item(
            "dissipated_normal",
            PyArray1::from_vec(py, col(&|x| x.dissipated_normal)),
        )?;
        d.set_item(
            "dissipated_tangential",
            PyArray1::from_vec(py, col(&|x| x.dissipated_tangential)),
        )?;
        d.set_item(
            "particle_contacts",
            PyArray1::from_vec(
                py,
                s.iter().map(|x| x.particle_contacts).collect::<Vec<u64>>(),
            ),
        )?;
        d.set_item(
            "wall_contacts",
            PyArray1::from_vec(py, s.iter().map(|x| x.wall_contacts).collect::<Vec<u64>>()),
        )?;
        Ok(d)
    }

    /// Wall-clock time per phase [s] as JSON text.
    fn timings_json(&self) -> String {
        serde_json::to_string(&self.inner.timings()).expect("timings serialise")
    }

    /// Collision statistics as JSON text.
    fn collision_statistics_json(&self) -> String {
        serde_json::to_string(&self.inner.collision_statistics()).expect("statistics serialise")
    }

    #[getter]
    fn time(&self) -> f64 {
        self.inner.time()
    }
    #[getter]
    fn dt(&self) -> f64 {
        self.inner.dt()
    }
    #[getter]
    fn collision_time(&self) -> f64 {
        self.inner.collision_time()
    }
    #[getter]
    fn steps(&self) -> u64 {
        self.inner.steps()
    }
    #[getter]
    fn threads(&self) -> usize {
        self.inner.threads()
    }
    #[getter]
    fn neighbor_builds(&self) -> u64 {
        self.inner.neighbor_builds()
    }
    /// Spatial re-sorts of the particle storage so far.
    #[getter]
    fn sorts(&self) -> u64 {
        self.inner.sorts()
    }
    /// Finer checks of the hybrid's neighbour list (pair by pair among near particles) so far.
    #[getter]
    fn near_checks(&self) -> u64 {
        self.inner.near_checks()
    }
    #[getter]
    fn skin(&self) -> f64 {
        self.inner.skin()
    }
    #[getter]
    fn scheme(&self) -> &'static str {
        self.inner.scheme.name()
    }
    #[getter]
    fn n(&self) -> usize {
        self.inner.particles().len()
    }
    #[getter]
    fn positions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let p = self.inner.particles();
        to_numpy(py, &p.by_id(&p.positions))
    }
    /// Positions with periodic images undone [m].
    #[getter]
    fn unwrapped_positions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let p = self.inner.particles();
        let l = self.inner.domain.lengths.unwrap_or([0.0; 3]);
        let u: Vec<[f64; 3]> = (0..p.len()).map(|i| p.unwrapped(i, l)).collect();
        to_numpy(py, &p.by_id(&u))
    }
    #[getter]
    fn velocities<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let p = self.inner.particles();
        to_numpy(py, &p.by_id(&p.velocities))
    }
    #[getter]
    fn angular_velocities<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let p = self.inner.particles();
        to_numpy(py, &p.by_id(&p.angular_velocities))
    }
    #[getter]
    fn radii<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        let p = self.inner.particles();
        PyArray1::from_vec(py, p.by_id(&p.radii))
    }
    #[getter]
    fn masses<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        let p = self.inner.particles();
        PyArray1::from_vec(py, p.by_id(&p.masses))
    }
    #[getter]
    fn ids<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u64>> {
        let p = self.inner.particles();
        PyArray1::from_vec(py, p.by_id(&p.ids))
    }
    #[getter]
    fn box_lengths(&self) -> Option<(f64, f64, f64)> {
        self.inner.domain.lengths.map(|l| (l[0], l[1], l[2]))
    }
    #[getter]
    fn periodic(&self) -> (bool, bool, bool) {
        let p = self.inner.domain.periodic;
        (p[0], p[1], p[2])
    }
    /// Current energies and contact counts (a sample of the present state).
    fn current<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.inner.sample();
        let d = PyDict::new(py);
        d.set_item("kinetic_energy", s.kinetic())?;
        d.set_item("kinetic_translational", s.kinetic_translational)?;
        d.set_item("kinetic_rotational", s.kinetic_rotational)?;
        d.set_item("elastic_energy", s.elastic)?;
        d.set_item("potential_energy", s.potential)?;
        d.set_item("total_energy", s.total())?;
        d.set_item("dissipated_energy", s.dissipated())?;
        d.set_item("contacts", s.contacts())?;
        Ok(d)
    }
    fn momentum(&self) -> (f64, f64, f64) {
        let p = self.inner.particles().momentum();
        (p[0], p[1], p[2])
    }
}

/// Generates the paper's bounding-box case (`hybrid_dem.BoundingBox`).
#[pyfunction]
#[pyo3(signature = (n, solids_fraction, restitution, stiffness, diameter, density, max_velocity,
                    seed, velocity_seed, friction, periodic, equilibration_sweeps,
                    size_ratio=1.0, size_distribution="uniform"))]
fn generate_bounding_box<'py>(
    py: Python<'py>,
    n: i64,
    solids_fraction: f64,
    restitution: f64,
    stiffness: f64,
    diameter: f64,
    density: f64,
    max_velocity: f64,
    seed: i64,
    velocity_seed: Option<i64>,
    friction: f64,
    periodic: (bool, bool, bool),
    equilibration_sweeps: i64,
    size_ratio: f64,
    size_distribution: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let non_negative = |name: &str, v: i64| -> PyResult<u64> {
        u64::try_from(v).map_err(|_| config_err(name, v, "must be >= 0"))
    };
    if n < 1 {
        return Err(config_err("n", n, "must be >= 1"));
    }
    let cfg = core::setup::BoundingBox {
        n: n as usize,
        solids_fraction,
        restitution,
        stiffness,
        diameter,
        density,
        max_velocity,
        seed: non_negative("seed", seed)?,
        velocity_seed: velocity_seed
            .map(|v| non_negative("velocity_seed", v))
            .transpose()?,
        friction,
        periodic: [periodic.0, periodic.1, periodic.2],
        equilibration_sweeps: non_negative("equilibration_sweeps", equilibration_sweeps)? as usize,
        size_ratio,
        size_distribution: core::setup::SizeDistribution::parse(size_distribution)
            .map_err(to_py_err)?,
    };
    let case = py.detach(|| cfg.generate()).map_err(to_py_err)?;
    let d = PyDict::new(py);
    d.set_item("positions", to_numpy(py, &case.positions)?)?;
    d.set_item("velocities", to_numpy(py, &case.velocities)?)?;
    d.set_item("radii", PyArray1::from_vec(py, case.radii))?;
    d.set_item("densities", PyArray1::from_vec(py, case.densities))?;
    d.set_item("box", case.domain.lengths.map(|l| (l[0], l[1], l[2])))?;
    d.set_item(
        "packing_json",
        serde_json::to_string(&case.packing).expect("report serialises"),
    )?;
    Ok(d)
}

/// Parses and validates a TOML case file; returns the complete case (defaults filled) as JSON.
/// `generated`: the text was made from settings that were not a file (a dict, a command line),
/// so messages do not name its lines.
#[pyfunction]
#[pyo3(signature = (text, origin, generated = false))]
fn parse_case(text: &str, origin: &str, generated: bool) -> PyResult<String> {
    let case = if generated {
        core::config::CaseFile::from_generated_toml(text, origin)
    } else {
        core::config::CaseFile::from_toml(text, origin)
    }
    .map_err(to_py_err)?;
    Ok(serde_json::to_string(&case).expect("case serialises"))
}

/// The cautions of a valid TOML case that the case alone decides (see `CaseFile::warnings`).
#[pyfunction]
fn case_warnings(text: &str, origin: &str) -> PyResult<Vec<String>> {
    let case = core::config::CaseFile::from_toml(text, origin).map_err(to_py_err)?;
    Ok(case.warnings())
}

/// Collision time t_coll = pi / omega_d [s] for effective mass `m_eff` [kg] (E6).
#[pyfunction]
fn collision_time(stiffness: f64, restitution: f64, m_eff: f64) -> PyResult<f64> {
    let law = core::ContactLaw::new(stiffness, restitution, 0.0).map_err(to_py_err)?;
    if !(m_eff.is_finite() && m_eff > 0.0) {
        return Err(config_err("m_eff", m_eff, "must be > 0 kg"));
    }
    Ok(law.collision_time(m_eff))
}

/// The instruction set this build of the core was compiled for: `x86-64-v3` (AVX2, FMA, BMI1/2,
/// what `make setup` picks where the machine has it), `x86-64-v2`, `x86-64` (the baseline), or the
/// architecture's name elsewhere. Results are bit for bit the same whichever it is (no
/// multiply-add is fused, no sum reordered).
fn build_target() -> &'static str {
    if cfg!(target_arch = "x86_64") {
        if cfg!(all(
            target_feature = "avx2",
            target_feature = "fma",
            target_feature = "bmi2",
            target_feature = "lzcnt",
            target_feature = "movbe"
        )) {
            "x86-64-v3"
        } else if cfg!(all(target_feature = "sse4.2", target_feature = "popcnt")) {
            "x86-64-v2"
        } else {
            "x86-64"
        }
    } else {
        std::env::consts::ARCH
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Simulation>()?;
    m.add_function(wrap_pyfunction!(generate_bounding_box, m)?)?;
    m.add_function(wrap_pyfunction!(parse_case, m)?)?;
    m.add_function(wrap_pyfunction!(case_warnings, m)?)?;
    m.add_function(wrap_pyfunction!(collision_time, m)?)?;
    m.add_function(wrap_pyfunction!(set_huge_pages, m)?)?;
    m.add_function(wrap_pyfunction!(huge_pages_from_environment, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("BUILD_TARGET", build_target())?;
    Ok(())
}
