//! The embedded DEM's scenarios handed to LIGGGHTS 3.8 (the open DEM code
//! of much of the recoating literature) and its results read back:
//! `recoater dem export --engine liggghts` and `recoater dem import
//! --engine liggghts` (docs/dem.md, "Running a scenario in LIGGGHTS").
//!
//! The export writes a LIGGGHTS input deck, `in.recoater`, with the walls
//! as triangle meshes (`*.stl`) and `scenario.json`, which names the
//! scenario and its parameters so that the import measures the dump with
//! the same code as the embedded run ([`dem::repose::measure_heap`]).
//!
//! How this model maps onto LIGGGHTS' (each rule from the LIGGGHTS 3.8
//! sources, `normal_model_hooke_stiffness.h`, `tangential_model_history.h`,
//! `rolling_model_epsd2.h`, `cohesion_model_sjkr.h`):
//! - Normal: this model's linear spring k is `model hooke/stiffness` with
//!   `kn` = k for every pair; its dashpot 2ζ√(m* k) is LIGGGHTS' m*·`gamman`
//!   with `gamman` = 2ζ√(k/m*), given per pair of atom types from the
//!   types' masses (each size class of the distribution is its own atom
//!   type, the walls one more).
//! - Tangential: `tangential history` with `kt` = (k_t/k_n) k and
//!   `gammat` = (k_t/k_n) `gamman`, as here. LIGGGHTS projects the
//!   stored displacement onto the new tangent plane without keeping its
//!   length, and limits the force by μ|F_n| (elastic plus damping); this
//!   model keeps the length and limits by μ(F_el + F_pull-off).
//! - Rolling: `rolling_friction epsd2`, whose rotational spring kt·R*² is
//!   this model's with the default rolling-to-tangential stiffness ratio 1,
//!   and whose torque limit μ_r R* |F_n| is this model's without the
//!   pull-off term; epsd2 has no rolling damper.
//! - Cohesion: LIGGGHTS has no DMT law. `cohesion sjkr` puts k_c times
//!   the overlap area (≈ 2πR*δ) on a contact, zero at first touch and
//!   growing with the overlap; this model puts the DMT pull-off 4πγR* on
//!   it from first touch, with a tail beyond. The rule: equal force at the
//!   overlap the stiffness is designed for, δ_ref = `max_overlap_rel` × the
//!   median radius, so k_c = 2γ/δ_ref. Cohesive runs are therefore an
//!   approximation; cohesion-free runs are the same model up to the
//!   differences above.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use dem::ReposeParams;
use dem::contact::{ContactModel, NormalLaw};
use dem::psd::Lognormal;
use dem::scenario;
use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, Normal};

/// What went wrong exporting or importing.
#[derive(Debug, thiserror::Error)]
pub enum LiggghtsError {
    /// The scenario cannot be expressed in LIGGGHTS.
    #[error("{0}")]
    Unsupported(String),
    /// A file of the run directory is missing or malformed.
    #[error("{path}: {msg}")]
    Input {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        msg: String,
    },
    /// An output file could not be written.
    #[error("{0}")]
    Write(String),
}

/// Size classes a distribution is split into (atom types 1..=N; the walls
/// are type N + 1). Each particle keeps its own diameter; its type sets
/// only the damping of its contacts, from the class's mass (within ±4 % of
/// its own damper for the thesis's distributions).
pub const SIZE_CLASSES: usize = 16;

/// One size class: diameter and volume (= mass) fraction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SizeClass {
    /// Diameter, µm.
    pub d_um: f64,
    /// Fraction of the powder's volume.
    pub volume_fraction: f64,
}

/// The distribution split into classes equally wide in ln d between its
/// truncation limits, each at its geometric centre, weighted by the
/// truncated lognormal's volume in it. A single size (σ = 0) is one class.
pub fn size_classes(psd: &Lognormal) -> Vec<SizeClass> {
    if psd.sigma == 0.0 || psd.d_min_um >= psd.d_max_um {
        return vec![SizeClass {
            d_um: psd.d_max_um,
            volume_fraction: 1.0,
        }];
    }
    let normal = Normal::new(psd.mu_ln_um, psd.sigma).expect("finite sigma");
    let (a, b) = (psd.d_min_um.ln(), psd.d_max_um.ln());
    let edge = |k: usize| a + (b - a) * k as f64 / SIZE_CLASSES as f64;
    let total = normal.cdf(b) - normal.cdf(a);
    (0..SIZE_CLASSES)
        .map(|k| SizeClass {
            d_um: (0.5 * (edge(k) + edge(k + 1))).exp(),
            volume_fraction: (normal.cdf(edge(k + 1)) - normal.cdf(edge(k))) / total,
        })
        .collect()
}

/// The class (0-based) whose ln d range holds `d_um` (the ends clamped).
fn class_of(classes: &[SizeClass], d_um: f64) -> usize {
    classes
        .iter()
        .enumerate()
        .min_by(|a, b| {
            let da = (a.1.d_um.ln() - d_um.ln()).abs();
            let db = (b.1.d_um.ln() - d_um.ln()).abs();
            da.total_cmp(&db)
        })
        .map_or(0, |(k, _)| k)
}

/// A LIGGGHTS data file (`atom_style granular`: id, type, diameter,
/// density, x, y, z) of `particles` (centre m, radius m) in the box
/// `[x_lo, x_hi, y_lo, y_hi, z_lo, z_hi]`.
fn data_file(
    particles: &[([f64; 3], f64)],
    classes: &[SizeClass],
    density: f64,
    b: [f64; 6],
) -> String {
    let mut s = format!(
        "recoater dem export: the column's particles\n\n{} atoms\n{} atom types\n\n\
         {:e} {:e} xlo xhi\n{:e} {:e} ylo yhi\n{:e} {:e} zlo zhi\n\nAtoms\n\n",
        particles.len(),
        classes.len() + 1,
        b[0],
        b[1],
        b[2],
        b[3],
        b[4],
        b[5]
    );
    for (i, (p, r)) in particles.iter().enumerate() {
        let t = class_of(classes, 2e6 * r) + 1;
        let _ = writeln!(
            s,
            "{} {t} {:e} {density} {:e} {:e} {:e}",
            i + 1,
            2.0 * r,
            p[0],
            p[1],
            p[2]
        );
    }
    s
}

/// `scenario.json` of an exported run: what the import needs to measure it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExportRecord {
    /// Always `liggghts`.
    pub engine: String,
    /// The scenario (`repose`).
    pub scenario: String,
    /// Its parameters, as the embedded model would run them.
    pub params: ReposeParams,
    /// Time step, s.
    pub dt_s: f64,
    /// Steps the deck runs in all.
    pub steps: u64,
    /// Particles the run starts with (the embedded run's column fill).
    pub particles: usize,
    /// The size classes and their atom types (1, 2, …).
    pub classes: Vec<SizeClass>,
    /// The SJKR cohesion energy density between particles, J/m³ (0: no
    /// cohesion), and between particles and walls.
    pub cohesion_energy_density_j_m3: [f64; 2],
}

/// What the export wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    /// The record also written as `scenario.json`.
    pub record: ExportRecord,
    /// Files written, relative to the directory.
    pub files: Vec<String>,
}

/// The run directory's deck file.
pub const DECK: &str = "in.recoater";
/// The starting particles, as a LIGGGHTS data file.
pub const DATA: &str = "particles.data";
/// The dump the deck writes at its end.
pub const FINAL_DUMP: &str = "final.dump";

/// A box along the x–z rectangle `[x0, x1] × [z0, z1]` spanning y from 0
/// to `w`, without its two faces normal to y (the axis is periodic), as
/// ASCII STL. Each face is tiled into triangles no longer than `tile` on a
/// side: LIGGGHTS bins a mesh by its largest triangle, and a triangle much
/// larger than the box is thin fails its set-up.
fn slab_stl(name: &str, x0: f64, x1: f64, z0: f64, z1: f64, w: f64, tile: f64) -> String {
    let mut s = format!("solid {name}\n");
    // Corners in order around the face; split into nu × nv rectangles.
    let mut quad = |n: [f64; 3], p: [[f64; 3]; 4]| {
        let len = |a: [f64; 3], b: [f64; 3]| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        };
        let nu = ((len(p[0], p[1]) / tile).ceil() as usize).max(1);
        let nv = ((len(p[0], p[3]) / tile).ceil() as usize).max(1);
        let at = |u: usize, v: usize| -> [f64; 3] {
            let (fu, fv) = (u as f64 / nu as f64, v as f64 / nv as f64);
            let mut q = [0.0; 3];
            for (k, qk) in q.iter_mut().enumerate() {
                *qk = p[0][k] + fu * (p[1][k] - p[0][k]) + fv * (p[3][k] - p[0][k]);
            }
            q
        };
        for u in 0..nu {
            for v in 0..nv {
                let c = [at(u, v), at(u + 1, v), at(u + 1, v + 1), at(u, v + 1)];
                for tri in [[c[0], c[1], c[2]], [c[0], c[2], c[3]]] {
                    let _ = writeln!(
                        s,
                        "facet normal {:e} {:e} {:e}\nouter loop",
                        n[0], n[1], n[2]
                    );
                    for q in tri {
                        let _ = writeln!(s, "vertex {:e} {:e} {:e}", q[0], q[1], q[2]);
                    }
                    s.push_str("endloop\nendfacet\n");
                }
            }
        }
    };
    quad(
        [0.0, 0.0, 1.0],
        [[x0, 0.0, z1], [x1, 0.0, z1], [x1, w, z1], [x0, w, z1]],
    );
    quad(
        [0.0, 0.0, -1.0],
        [[x0, 0.0, z0], [x0, w, z0], [x1, w, z0], [x1, 0.0, z0]],
    );
    quad(
        [-1.0, 0.0, 0.0],
        [[x0, 0.0, z0], [x0, 0.0, z1], [x0, w, z1], [x0, w, z0]],
    );
    quad(
        [1.0, 0.0, 0.0],
        [[x1, 0.0, z0], [x1, w, z0], [x1, w, z1], [x1, 0.0, z1]],
    );
    let _ = writeln!(s, "endsolid {name}");
    s
}

/// One `fix property/global … peratomtypepair` line.
fn pair_property(id: &str, name: &str, types: usize, v: impl Fn(usize, usize) -> f64) -> String {
    let mut s = format!("fix {id} all property/global {name} peratomtypepair {types}");
    for i in 1..=types {
        for j in 1..=types {
            let _ = write!(s, " {:.6e}", v(i, j));
        }
    }
    s.push('\n');
    s
}

/// The contact model's LIGGGHTS settings: material property lines and the
/// model words for `pair_style gran` and `fix wall/gran`.
struct Contact {
    properties: String,
    /// The model names (`model … tangential … rolling_friction …`).
    model: String,
    /// Their settings, which `fix wall/gran` takes after its own keywords.
    settings: String,
    cohesion: [f64; 2],
}

fn contact(
    model: &ContactModel,
    classes: &[SizeClass],
    density: f64,
    r_ref_m: f64,
    max_overlap_rel: f64,
) -> Contact {
    let types = classes.len() + 1;
    let mass = |t: usize| -> Option<f64> {
        classes.get(t - 1).map(|c| {
            let r = 0.5e-6 * c.d_um;
            density * 4.0 / 3.0 * std::f64::consts::PI * r * r * r
        })
    };
    // Reduced mass of a pair of types; against a wall, the particle's own.
    let m_star = |i: usize, j: usize| match (mass(i), mass(j)) {
        (Some(a), Some(b)) => a * b / (a + b),
        (Some(a), None) | (None, Some(a)) => a,
        (None, None) => mass(1).unwrap_or(0.0),
    };
    let is_wall = |i: usize, j: usize| i == types || j == types;
    let k = model.stiffness;
    // LIGGGHTS multiplies `gamman` by the pair's m*: 2ζ√(m* k) / m*.
    let gamma_n = |i, j| 2.0 * model.damping * (k / m_star(i, j)).sqrt();
    let inter = |i, j| {
        if is_wall(i, j) {
            model.wall
        } else {
            model.particle
        }
    };
    let delta_ref = max_overlap_rel * r_ref_m;
    // γ = pull-off per radius / 4π; k_c = 2γ / δ_ref.
    let k_c = |i, j| {
        let gamma = inter(i, j).pull_off_per_radius_n_m / (4.0 * std::f64::consts::PI);
        2.0 * gamma / delta_ref
    };
    let rolling = model.particle.rolling_friction > 0.0 || model.wall.rolling_friction > 0.0;
    let cohesive = k_c(1, 1) > 0.0 || k_c(1, types) > 0.0;
    let mut properties = String::new();
    properties += &pair_property("m_kn", "kn", types, |_, _| k);
    properties += &pair_property("m_kt", "kt", types, |_, _| model.kt_ratio * k);
    properties += &pair_property("m_gn", "gamman", types, gamma_n);
    properties += &pair_property("m_gt", "gammat", types, |i, j| {
        model.kt_ratio * gamma_n(i, j)
    });
    properties += &pair_property("m_mu", "coefficientFriction", types, |i, j| {
        inter(i, j).friction
    });
    if rolling {
        properties += &pair_property("m_mur", "coefficientRollingFriction", types, |i, j| {
            inter(i, j).rolling_friction
        });
    }
    if cohesive {
        properties += &pair_property("m_kc", "cohesionEnergyDensity", types, k_c);
    }
    // LIGGGHTS wants the models in this order: normal, tangential,
    // cohesion, rolling.
    let mut words = String::from("model hooke/stiffness tangential history");
    if cohesive {
        words += " cohesion sjkr";
    }
    if rolling {
        words += " rolling_friction epsd2";
    }
    Contact {
        properties,
        model: words,
        settings: "tangential_damping on".into(),
        cohesion: [k_c(1, 1), k_c(1, types)],
    }
}

/// Writes the lifted-column angle-of-repose scenario (`recoater dem
/// repose`) as a LIGGGHTS run in `dir` (created if missing).
///
/// # Errors
/// [`LiggghtsError::Unsupported`] for parameters that do not validate or
/// a contact law the export does not map (Hertz); nothing is written then.
/// [`LiggghtsError::Write`] if a file cannot be written.
pub fn export_repose(p: &ReposeParams, dir: &Path) -> Result<Exported, LiggghtsError> {
    p.validate().map_err(|e| LiggghtsError::Unsupported(e.0))?;
    if p.contact.law != NormalLaw::LinearSpring {
        return Err(LiggghtsError::Unsupported(
            "the LIGGGHTS export maps the linear spring only (contact.law = linear_spring)".into(),
        ));
    }
    let psd = p.powder.fit();
    let model = scenario::contact_model(&p.contact, &psd, p.density_kg_m3);
    let dt = scenario::time_step_s(&model, &psd, p.density_kg_m3, p.numerics.dt_safety);
    let skin = p.numerics.skin_rel * 0.5e-6 * psd.d50_um();
    let dmax = psd.d_max_um * 1e-6;
    let (l, w) = (p.platform_um * 1e-6, p.width_um * 1e-6);
    let (c, h) = (p.column_width_um * 1e-6, p.column_height_um * 1e-6);
    let drop_z = -3.0 * dmax;
    let vl = p.lift_velocity_mm_s * 1e-3;
    // The same step counts as `dem::run_repose`.
    let lift_steps = ((h + dmax) / vl / dt).ceil() as u64;
    let relax_steps = (p.relax_ms * 1e-3 / dt).ceil() as u64;
    let lifted = lift_steps as f64 * dt * vl;
    let wt = 2.0 * dmax;
    let tile = w / 3.0;
    let classes = size_classes(&psd);
    let types = classes.len() + 1;
    let ct = contact(
        &model,
        &classes,
        p.density_kg_m3,
        0.5e-6 * psd.d50_um(),
        p.contact.max_overlap_rel,
    );
    // The box holds the column walls at the top of their lift (LIGGGHTS
    // stops on a mesh outside it); the platform's underside sits half a
    // d_max above the box floor, below which particles are lost, as the
    // embedded run removes them below `drop_z`.
    let (x_lo, x_hi) = (-0.5 * l - 4.0 * dmax, 0.5 * l + 4.0 * dmax);
    let (z_lo, z_hi) = (drop_z - dmax, 2.0 * h + lifted + 2.0 * dmax);
    let fill = dem::repose::column_fill(p).map_err(|e| LiggghtsError::Unsupported(e.0))?;
    let data = data_file(
        &fill,
        &classes,
        p.density_kg_m3,
        [x_lo, x_hi, 0.0, w, z_lo, z_hi],
    );

    let mut d = String::new();
    let _ = writeln!(
        d,
        "# recoater dem export --engine liggghts: the lifted-column angle of repose\n\
         # (recoater dem repose; docs/dem.md). {:.0}–{:.0} µm powder, γ/γ0 = {}, μ = {}, μ_r = {}, seed {}.",
        psd.d_min_um,
        psd.d_max_um,
        p.contact.surface_energy_ratio,
        p.contact.friction,
        p.contact.rolling_friction,
        p.seed
    );
    d += "atom_style granular\natom_modify map array\nboundary f p f\nnewton off\n\
          communicate single vel yes\nunits si\nprocessors * 1 1\n";
    // The embedded run's own column fill, particle for particle.
    let _ = writeln!(
        d,
        "read_data {DATA}\nneighbor {skin:e} bin\nneigh_modify delay 0"
    );
    d += &ct.properties;
    let _ = writeln!(
        d,
        "pair_style gran {} {}\npair_coeff * *\ntimestep {dt:e}",
        ct.model, ct.settings
    );
    d += "fix gravity all gravity 9.81 vector 0.0 0.0 -1.0\n";
    let _ = writeln!(
        d,
        "fix platform all mesh/surface file platform.stl type {types}\n\
         fix column_l all mesh/surface file column-left.stl type {types}\n\
         fix column_r all mesh/surface file column-right.stl type {types}\n\
         fix walls all wall/gran {m} mesh n_meshes 3 meshes platform column_l column_r {s}",
        m = ct.model,
        s = ct.settings
    );
    d += "fix integrate all nve/sphere\nthermo_style custom step atoms ke cpu\nthermo 10000\n\
          thermo_modify lost ignore norm no\n";
    let _ = writeln!(
        d,
        "fix lift_l all move/mesh mesh column_l linear 0 0 {vl:e}\n\
         fix lift_r all move/mesh mesh column_r linear 0 0 {vl:e}\nrun {lift_steps}"
    );
    // LIGGGHTS takes one mesh wall fix only, so the column stays where the
    // lift left it, its lower edge a d_max above where the fill's top was:
    // out of the heap's reach, as the embedded run's column taken away.
    // Powder carried up inside the column goes with it (the embedded run
    // removes particles whose bottom is above the column's edge less half
    // a d_max; by centres, a median radius higher).
    let stuck = lifted - 0.5 * dmax + 0.5e-6 * psd.d50_um();
    let _ = writeln!(
        d,
        "region stuck block INF INF INF INF {stuck:e} INF units box\ndelete_atoms region stuck\n\
         unfix lift_l\nunfix lift_r\n\
         run {relax_steps}\nwrite_dump all custom {FINAL_DUMP} id type x y z vx vy vz radius"
    );
    let record = ExportRecord {
        engine: "liggghts".into(),
        scenario: "repose".into(),
        params: *p,
        dt_s: dt,
        steps: lift_steps + relax_steps,
        particles: fill.len(),
        classes,
        cohesion_energy_density_j_m3: ct.cohesion,
    };
    let files = [
        (
            "platform.stl",
            slab_stl(
                "platform",
                -0.5 * l,
                0.5 * l,
                z_lo + 0.5 * dmax,
                0.0,
                w,
                tile,
            ),
        ),
        (
            "column-left.stl",
            slab_stl("column_l", -0.5 * c - wt, -0.5 * c, 0.0, 2.0 * h, w, tile),
        ),
        (
            "column-right.stl",
            slab_stl("column_r", 0.5 * c, 0.5 * c + wt, 0.0, 2.0 * h, w, tile),
        ),
        (DECK, d),
        (DATA, data),
        (
            "scenario.json",
            serde_json::to_string_pretty(&record).expect("records serialize"),
        ),
    ];
    std::fs::create_dir_all(dir)
        .map_err(|e| LiggghtsError::Write(format!("{}: {e}", dir.display())))?;
    for (name, text) in &files {
        crate::fsutil::write_atomic(&dir.join(name), text.as_bytes())
            .map_err(|e| LiggghtsError::Write(e.to_string()))?;
    }
    Ok(Exported {
        record,
        files: files.iter().map(|(n, _)| (*n).to_string()).collect(),
    })
}

/// Particles of a LIGGGHTS dump: positions (m) and radii (m).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Dump {
    /// Time step of the dump.
    pub timestep: u64,
    /// Centres, m.
    pub positions: Vec<[f64; 3]>,
    /// Radii, m.
    pub radii: Vec<f64>,
}

/// Reads a LIGGGHTS (LAMMPS) text dump of one snapshot with columns `x y
/// z radius` among others, in any order.
///
/// # Errors
/// A message naming the line that is wrong.
pub fn parse_dump(text: &str) -> Result<Dump, String> {
    let mut lines = text.lines().enumerate();
    let mut dump = Dump::default();
    let mut atoms: Option<usize> = None;
    let mut cols: Option<[usize; 4]> = None;
    while let Some((no, line)) = lines.next() {
        let line = line.trim();
        if line == "ITEM: TIMESTEP" {
            let (_, v) = lines.next().ok_or("the file ends after ITEM: TIMESTEP")?;
            dump.timestep = v
                .trim()
                .parse()
                .map_err(|_| format!("line {}: not a time step: {v:?}", no + 2))?;
        } else if line == "ITEM: NUMBER OF ATOMS" {
            let (_, v) = lines
                .next()
                .ok_or("the file ends after ITEM: NUMBER OF ATOMS")?;
            atoms = Some(
                v.trim()
                    .parse()
                    .map_err(|_| format!("line {}: not an atom count: {v:?}", no + 2))?,
            );
        } else if let Some(names) = line.strip_prefix("ITEM: ATOMS") {
            let names: Vec<&str> = names.split_whitespace().collect();
            let find = |n: &str| {
                names
                    .iter()
                    .position(|c| *c == n)
                    .ok_or_else(|| format!("line {}: no column {n:?} in {names:?}", no + 1))
            };
            let c = [find("x")?, find("y")?, find("z")?, find("radius")?];
            cols = Some(c);
            let n = atoms.ok_or(format!(
                "line {}: ITEM: ATOMS before NUMBER OF ATOMS",
                no + 1
            ))?;
            let width = names.len();
            for k in 0..n {
                let (ln, row) = lines
                    .next()
                    .ok_or_else(|| format!("the file ends after {k} of {n} atoms"))?;
                let v: Vec<&str> = row.split_whitespace().collect();
                if v.len() != width {
                    return Err(format!(
                        "line {}: {} values, the header names {width}",
                        ln + 1,
                        v.len()
                    ));
                }
                let num = |i: usize| -> Result<f64, String> {
                    v[i].parse::<f64>()
                        .ok()
                        .filter(|x| x.is_finite())
                        .ok_or_else(|| format!("line {}: not a number: {:?}", ln + 1, v[i]))
                };
                dump.positions.push([num(c[0])?, num(c[1])?, num(c[2])?]);
                let r = num(c[3])?;
                if r <= 0.0 {
                    return Err(format!("line {}: radius {r} is not positive", ln + 1));
                }
                dump.radii.push(r);
            }
        }
    }
    if cols.is_none() {
        return Err("no ITEM: ATOMS section".into());
    }
    Ok(dump)
}

/// What the import measured: the embedded run's `metrics.json` fields for
/// the scenario, plus where they came from.
#[derive(Debug, Clone, Serialize)]
pub struct Imported {
    /// Always `liggghts`.
    pub engine: String,
    /// Angle of repose, degrees (mean of both flanks).
    pub angle_deg: f64,
    /// Left flank, degrees.
    pub left_deg: f64,
    /// Right flank, degrees.
    pub right_deg: f64,
    /// Fixed-base angle, degrees.
    pub base_angle_deg: f64,
    /// Heap height, µm.
    pub height_um: f64,
    /// Particles the run started with.
    pub particles: usize,
    /// Particles left on the platform.
    pub particles_on_platform: usize,
    /// Time steps.
    pub steps: u64,
    /// Time LIGGGHTS spent in its runs, s (0 without a log).
    pub wall_time_s: f64,
    /// The parameters run.
    pub params: ReposeParams,
    /// Silhouette (x µm, height µm); written as `profile.csv`.
    #[serde(skip)]
    pub profile: Vec<(f64, f64)>,
}

fn read(path: &Path) -> Result<String, LiggghtsError> {
    std::fs::read_to_string(path).map_err(|e| LiggghtsError::Input {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })
}

/// Reads an exported run's `scenario.json` and final dump (and, if
/// present, `log.liggghts`) and measures the heap with the embedded run's
/// code.
///
/// # Errors
/// [`LiggghtsError::Input`] naming the file and what is wrong.
pub fn import(dir: &Path) -> Result<Imported, LiggghtsError> {
    let rec_path = dir.join("scenario.json");
    let record: ExportRecord =
        serde_json::from_str(&read(&rec_path)?).map_err(|e| LiggghtsError::Input {
            path: rec_path.clone(),
            msg: e.to_string(),
        })?;
    if record.engine != "liggghts" || record.scenario != "repose" {
        return Err(LiggghtsError::Input {
            path: rec_path,
            msg: format!(
                "engine {:?}, scenario {:?}: expected liggghts, repose",
                record.engine, record.scenario
            ),
        });
    }
    let dump_path = dir.join(FINAL_DUMP);
    let dump = parse_dump(&read(&dump_path)?).map_err(|msg| LiggghtsError::Input {
        path: dump_path.clone(),
        msg,
    })?;
    let p = &record.params;
    let dmax = p.powder.fit().d_max_um * 1e-6;
    // Below the platform's top by more than 3 d_max a particle is falling
    // off (the embedded run removes it there).
    let active: Vec<bool> = dump.positions.iter().map(|q| q[2] >= -3.0 * dmax).collect();
    let heap = dem::repose::measure_heap(p, &dump.positions, &dump.radii, &active);
    let log = std::fs::read_to_string(dir.join("log.liggghts")).unwrap_or_default();
    Ok(Imported {
        engine: "liggghts".into(),
        angle_deg: heap.angle_deg,
        left_deg: heap.left_deg,
        right_deg: heap.right_deg,
        base_angle_deg: heap.base_angle_deg,
        height_um: heap.height_um,
        particles: record.particles,
        particles_on_platform: heap.particles_on_platform,
        steps: record.steps,
        wall_time_s: wall_time_s(&log),
        params: record.params,
        profile: heap.profile,
    })
}

/// Time LIGGGHTS spent in its runs, s: the sum of its "Loop time of T on
/// P procs …" lines (0 without a log).
fn wall_time_s(log: &str) -> f64 {
    log.lines()
        .filter_map(|l| l.strip_prefix("Loop time of "))
        .filter_map(|rest| rest.split_whitespace().next()?.parse::<f64>().ok())
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_classes_cover_the_distribution_by_volume() {
        let psd = dem::SizeSpec::MEDIUM.fit();
        let c = size_classes(&psd);
        assert_eq!(c.len(), SIZE_CLASSES);
        let total: f64 = c.iter().map(|k| k.volume_fraction).sum();
        assert!((total - 1.0).abs() < 1e-12, "{total}");
        assert!(c.windows(2).all(|w| w[0].d_um < w[1].d_um));
        assert!(c[0].d_um > psd.d_min_um && c[SIZE_CLASSES - 1].d_um < psd.d_max_um);
        // The volume median of the classes is near the distribution's.
        let mut acc = 0.0;
        let median = c
            .iter()
            .find(|k| {
                acc += k.volume_fraction;
                acc >= 0.5
            })
            .unwrap();
        assert!((median.d_um / psd.d50_um()).ln().abs() < 0.2);
    }

    #[test]
    fn a_dump_is_read_by_its_header_and_bad_rows_are_named() {
        let text = "ITEM: TIMESTEP\n42\nITEM: NUMBER OF ATOMS\n2\nITEM: BOX BOUNDS ff pp ff\n0 1\n0 1\n0 1\n\
                    ITEM: ATOMS id type radius x y z\n1 1 1.5e-5 0.1 0.2 0.3\n2 3 2e-5 -0.1 0 1e-4\n";
        let d = parse_dump(text).unwrap();
        assert_eq!(d.timestep, 42);
        assert_eq!(d.positions, vec![[0.1, 0.2, 0.3], [-0.1, 0.0, 1e-4]]);
        assert_eq!(d.radii, vec![1.5e-5, 2e-5]);
        let bad = text.replace("2e-5 -0.1", "2e-5 nan");
        assert_eq!(
            parse_dump(&bad).unwrap_err(),
            "line 11: not a number: \"nan\""
        );
        let short = text.replace("\n2 3 2e-5 -0.1 0 1e-4\n", "\n");
        assert_eq!(
            parse_dump(&short).unwrap_err(),
            "the file ends after 1 of 2 atoms"
        );
        let no_r = text.replace("radius", "diameter");
        assert!(
            parse_dump(&no_r)
                .unwrap_err()
                .contains("no column \"radius\"")
        );
    }

    #[test]
    fn wall_time_is_read_from_the_log() {
        let log = "Loop time of 5.95 on 1 procs for 55190 steps with 353 atoms\nx\n\
                   Loop time of 0.5 on 1 procs for 15425 steps with 307 atoms\n";
        assert_eq!(wall_time_s(log), 6.45);
        assert_eq!(wall_time_s("nothing"), 0.0);
    }
}
