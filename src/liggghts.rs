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

use dem::contact::Interaction;
use dem::contact::{ContactModel, NormalLaw};
use dem::psd::Lognormal;
use dem::scenario;
use dem::{RecoatParams, ReposeParams};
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
    types: usize,
    density: f64,
    b: [f64; 6],
) -> String {
    let mut s = format!(
        "recoater dem export: the column's particles\n\n{} atoms\n{} atom types\n\n\
         {:e} {:e} xlo xhi\n{:e} {:e} ylo yhi\n{:e} {:e} zlo zhi\n\nAtoms\n\n",
        particles.len(),
        types,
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

/// The scenario an export holds, with its parameters as the embedded
/// model would run them.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "scenario", content = "params", rename_all = "snake_case")]
pub enum ExportedScenario {
    /// The lifted-column angle of repose.
    Repose(ReposeParams),
    /// Spreading one layer.
    Recoat(RecoatParams),
}

/// `scenario.json` of an exported run: what the import needs to measure it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExportRecord {
    /// Always `liggghts`.
    pub engine: String,
    /// The scenario and its parameters (`scenario`, `params`).
    #[serde(flatten)]
    pub scenario: ExportedScenario,
    /// Time step, s.
    pub dt_s: f64,
    /// Steps the deck runs in all.
    pub steps: u64,
    /// The step at which the blade starts (spreading runs; 0 otherwise).
    #[serde(default)]
    pub move_start_step: u64,
    /// Particles the run starts with (the embedded run's own).
    pub particles: usize,
    /// The size classes and their atom types (1, 2, …).
    pub classes: Vec<SizeClass>,
    /// The SJKR cohesion energy density between particles, J/m³ (0: no
    /// cohesion), and between a particle and the last wall type.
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
/// The blade force log of a spreading run.
pub const FORCES: &str = "forces.txt";
/// The dump the deck writes at its end.
pub const FINAL_DUMP: &str = "final.dump";

/// The surface swept along y, from 0 to `w`, by the polyline `pts` in
/// the x–z plane (closed back to its start if `closed`), as ASCII STL: no
/// faces normal to y, the axis being periodic. Each strip is tiled into
/// triangles no longer than `tile` on a side: LIGGGHTS bins a mesh by its
/// largest triangle, and one much larger than a thin box fails its set-up.
fn prism_stl(name: &str, pts: &[[f64; 2]], closed: bool, w: f64, tile: f64) -> String {
    let mut s = format!("solid {name}\n");
    let n = pts.len();
    let edges = if closed { n } else { n - 1 };
    for e in 0..edges {
        let (a, b) = (pts[e], pts[(e + 1) % n]);
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        let nu = ((len / tile).ceil() as usize).max(1);
        let nv = ((w / tile).ceil() as usize).max(1);
        // The normal in the x–z plane, either side (LIGGGHTS meshes are
        // two-sided).
        let nrm = if len > 0.0 {
            [(b[1] - a[1]) / len, 0.0, -(b[0] - a[0]) / len]
        } else {
            [0.0, 0.0, 1.0]
        };
        let at = |u: usize, v: usize| -> [f64; 3] {
            let f = u as f64 / nu as f64;
            [
                a[0] + f * (b[0] - a[0]),
                w * v as f64 / nv as f64,
                a[1] + f * (b[1] - a[1]),
            ]
        };
        for u in 0..nu {
            for v in 0..nv {
                let c = [at(u, v), at(u + 1, v), at(u + 1, v + 1), at(u, v + 1)];
                for tri in [[c[0], c[1], c[2]], [c[0], c[2], c[3]]] {
                    let _ = writeln!(
                        s,
                        "facet normal {:e} {:e} {:e}\nouter loop",
                        nrm[0], nrm[1], nrm[2]
                    );
                    for q in tri {
                        let _ = writeln!(s, "vertex {:e} {:e} {:e}", q[0], q[1], q[2]);
                    }
                    s.push_str("endloop\nendfacet\n");
                }
            }
        }
    }
    let _ = writeln!(s, "endsolid {name}");
    s
}

/// The outline of the rectangle `[x0, x1] × [z0, z1]`, its two lower
/// corners rounded with radius `r` (8 segments each).
fn outline(x0: f64, x1: f64, z0: f64, z1: f64, r: f64) -> Vec<[f64; 2]> {
    let r = r.min(0.5 * (x1 - x0)).min(0.5 * (z1 - z0)).max(0.0);
    let mut p = vec![[x0, z1]];
    if r > 0.0 {
        let arc = |c: [f64; 2], from: f64, p: &mut Vec<[f64; 2]>| {
            for k in 0..=8 {
                let t = from + std::f64::consts::FRAC_PI_2 * f64::from(k) / 8.0;
                p.push([c[0] + r * t.cos(), c[1] + r * t.sin()]);
            }
        };
        arc([x0 + r, z0 + r], std::f64::consts::PI, &mut p);
        arc([x1 - r, z0 + r], 1.5 * std::f64::consts::PI, &mut p);
    } else {
        p.push([x0, z0]);
        p.push([x1, z0]);
    }
    p.push([x1, z1]);
    p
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
    walls: &[Interaction],
    density: f64,
    r_ref_m: f64,
    max_overlap_rel: f64,
) -> Contact {
    let nc = classes.len();
    let types = nc + walls.len();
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
    let k = model.stiffness;
    // LIGGGHTS multiplies `gamman` by the pair's m*: 2ζ√(m* k) / m*.
    let gamma_n = |i, j| 2.0 * model.damping * (k / m_star(i, j)).sqrt();
    // A wall type's coefficients (two walls never meet).
    let inter = |i: usize, j: usize| {
        let t = i.max(j);
        if t > nc {
            walls[t - nc - 1]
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
    let rolling = (1..=types).any(|t| inter(1, t).rolling_friction > 0.0);
    let cohesive = (1..=types).any(|t| k_c(1, t) > 0.0);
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

/// What every export shares: the contact model, time step, skin, classes
/// and the contact settings for walls of the given coefficients.
struct Common {
    dt: f64,
    skin: f64,
    classes: Vec<SizeClass>,
    contact: Contact,
}

fn common(
    contact: &dem::ContactParams,
    powder: &dem::SizeSpec,
    numerics: &dem::Numerics,
    density: f64,
    walls: impl FnOnce(&ContactModel) -> Vec<Interaction>,
) -> Result<Common, LiggghtsError> {
    if contact.law != NormalLaw::LinearSpring {
        return Err(LiggghtsError::Unsupported(
            "the LIGGGHTS export maps the linear spring only (contact.law = linear_spring)".into(),
        ));
    }
    let psd = powder.fit();
    let model = scenario::contact_model(contact, &psd, density);
    let dt = scenario::time_step_s(&model, &psd, density, numerics.dt_safety);
    let classes = size_classes(&psd);
    let ct = self::contact(
        &model,
        &classes,
        &walls(&model),
        density,
        0.5e-6 * psd.d50_um(),
        contact.max_overlap_rel,
    );
    Ok(Common {
        dt,
        skin: numerics.skin_rel * 0.5e-6 * psd.d50_um(),
        classes,
        contact: ct,
    })
}

/// The deck's opening: units, the data file, the neighbour list, the
/// contact law, gravity and the walls (`meshes`: id, STL file, type).
fn preamble(d: &mut String, c: &Common, meshes: &[(&str, &str, usize)]) {
    *d += "atom_style granular\natom_modify map array\nboundary f p f\nnewton off\n\
           communicate single vel yes\nunits si\nprocessors * 1 1\n";
    // The embedded run's own starting particles, one for one.
    let _ = writeln!(
        d,
        "read_data {DATA}\nneighbor {:e} bin\nneigh_modify delay 0",
        c.skin
    );
    *d += &c.contact.properties;
    let _ = writeln!(
        d,
        "pair_style gran {} {}\npair_coeff * *\ntimestep {:e}",
        c.contact.model, c.contact.settings, c.dt
    );
    *d += "fix gravity all gravity 9.81 vector 0.0 0.0 -1.0\n";
    let mut ids = Vec::new();
    for (id, file, t) in meshes {
        let style = if *id == "blade" {
            "mesh/surface/stress"
        } else {
            "mesh/surface"
        };
        let _ = writeln!(d, "fix {id} all {style} file {file} type {t}");
        ids.push(*id);
    }
    // LIGGGHTS takes one mesh-wall fix only: every mesh in it.
    let _ = writeln!(
        d,
        "fix walls all wall/gran {} mesh n_meshes {} meshes {} {}",
        c.contact.model,
        ids.len(),
        ids.join(" "),
        c.contact.settings
    );
    *d += "fix integrate all nve/sphere\nthermo_style custom step atoms ke cpu\nthermo 10000\n\
           thermo_modify lost ignore norm no\n";
}

/// Writes the meshes, the deck, the data file and `scenario.json` into
/// `dir` (created if missing).
fn write_run(
    dir: &Path,
    mut files: Vec<(&str, String)>,
    deck: String,
    data: String,
    record: ExportRecord,
) -> Result<Exported, LiggghtsError> {
    files.push((DECK, deck));
    files.push((DATA, data));
    files.push((
        "scenario.json",
        serde_json::to_string_pretty(&record).expect("records serialize"),
    ));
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

/// Writes the lifted-column angle-of-repose scenario (`recoater dem
/// repose`) as a LIGGGHTS run in `dir` (created if missing).
///
/// # Errors
/// [`LiggghtsError::Unsupported`] for parameters that do not validate or
/// a contact law the export does not map (Hertz); nothing is written then.
/// [`LiggghtsError::Write`] if a file cannot be written.
pub fn export_repose(p: &ReposeParams, dir: &Path) -> Result<Exported, LiggghtsError> {
    p.validate().map_err(|e| LiggghtsError::Unsupported(e.0))?;
    let c = common(&p.contact, &p.powder, &p.numerics, p.density_kg_m3, |m| {
        vec![m.wall]
    })?;
    let psd = p.powder.fit();
    let dmax = psd.d_max_um * 1e-6;
    let (l, w) = (p.platform_um * 1e-6, p.width_um * 1e-6);
    let (cw, h) = (p.column_width_um * 1e-6, p.column_height_um * 1e-6);
    let drop_z = -3.0 * dmax;
    let vl = p.lift_velocity_mm_s * 1e-3;
    // The same step counts as `dem::run_repose`.
    let lift_steps = ((h + dmax) / vl / c.dt).ceil() as u64;
    let relax_steps = (p.relax_ms * 1e-3 / c.dt).ceil() as u64;
    let lifted = lift_steps as f64 * c.dt * vl;
    let wt = 2.0 * dmax;
    let tile = w / 3.0;
    let wall_type = c.classes.len() + 1;
    // The box holds the column walls at the top of their lift (LIGGGHTS
    // stops on a mesh outside it); the platform's underside sits half a
    // d_max above the box floor, below which particles are lost, as the
    // embedded run removes them below `drop_z`.
    let (x_lo, x_hi) = (-0.5 * l - 4.0 * dmax, 0.5 * l + 4.0 * dmax);
    let (z_lo, z_hi) = (drop_z - dmax, 2.0 * h + lifted + 2.0 * dmax);
    let fill = dem::repose::column_fill(p).map_err(|e| LiggghtsError::Unsupported(e.0))?;
    let data = data_file(
        &fill,
        &c.classes,
        wall_type,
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
    preamble(
        &mut d,
        &c,
        &[
            ("platform", "platform.stl", wall_type),
            ("column_l", "column-left.stl", wall_type),
            ("column_r", "column-right.stl", wall_type),
        ],
    );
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
        scenario: ExportedScenario::Repose(*p),
        dt_s: c.dt,
        steps: lift_steps + relax_steps,
        move_start_step: 0,
        particles: fill.len(),
        classes: c.classes.clone(),
        cohesion_energy_density_j_m3: c.contact.cohesion,
    };
    let slab = |x0: f64, x1: f64, z0: f64, z1: f64| outline(x0, x1, z0, z1, 0.0);
    let files = vec![
        (
            "platform.stl",
            prism_stl(
                "platform",
                &slab(-0.5 * l, 0.5 * l, z_lo + 0.5 * dmax, 0.0),
                true,
                w,
                tile,
            ),
        ),
        (
            "column-left.stl",
            prism_stl(
                "column_l",
                &slab(-0.5 * cw - wt, -0.5 * cw, 0.0, 2.0 * h),
                true,
                w,
                tile,
            ),
        ),
        (
            "column-right.stl",
            prism_stl(
                "column_r",
                &slab(0.5 * cw, 0.5 * cw + wt, 0.0, 2.0 * h),
                true,
                w,
                tile,
            ),
        ),
    ];
    write_run(dir, files, d, data, record)
}

/// Writes the spreading scenario (`recoater dem recoat`) as a LIGGGHTS
/// run in `dir` (created if missing): the embedded run's own heap on the
/// supply floor, the blade (its lower edge rounded as here) pushing it
/// over the build plate at the run's velocity, the blade force logged at
/// the run's sample interval (`forces.txt`).
///
/// # Errors
/// As [`export_repose`].
pub fn export_recoat(p: &RecoatParams, dir: &Path) -> Result<Exported, LiggghtsError> {
    p.validate().map_err(|e| LiggghtsError::Unsupported(e.0))?;
    let plate = |m: &ContactModel| Interaction {
        friction: p.plate_friction,
        rolling_friction: p.plate_rolling_friction,
        pull_off_per_radius_n_m: m.wall.pull_off_per_radius_n_m,
    };
    let c = common(&p.contact, &p.powder, &p.numerics, p.density_kg_m3, |m| {
        vec![m.wall, plate(m)]
    })?;
    let psd = p.powder.fit();
    let dmax = psd.d_max_um * 1e-6;
    let g = dem::recoat::RecoatGeometry::of(p);
    let (blade_type, plate_type) = (c.classes.len() + 1, c.classes.len() + 2);
    let v = p.velocity_mm_s * 1e-3;
    // The embedded run settles until at rest or `settle_ms`; LIGGGHTS
    // settles for the whole `settle_ms` (a heap at rest stays so). The
    // blade then runs as far, and the layer relaxes as long, as there.
    let settle_steps = (p.settle_ms * 1e-3 / c.dt).ceil() as u64;
    let move_steps = ((g.x_end_m - g.blade_start_m) / v / c.dt).ceil() as u64;
    let relax_steps = (p.relax_ms * 1e-3 / c.dt).ceil() as u64;
    let sample_steps = ((p.sample_interval_us * 1e-6 / c.dt).round() as u64).max(1);
    let heap_h = g.heap_height_m;
    let blade_top = g.gap_m + 3.0 * heap_h + 1e-3;
    let lo = g.domain.lo;
    let hi = [g.domain.hi[0], g.width_m, blade_top + dmax];
    let fill = dem::recoat::heap_fill(p).map_err(|e| LiggghtsError::Unsupported(e.0))?;
    let data = data_file(
        &fill,
        &c.classes,
        plate_type,
        p.density_kg_m3,
        [lo[0], hi[0], 0.0, g.width_m, lo[2], hi[2]],
    );
    let mut d = String::new();
    let _ = writeln!(
        d,
        "# recoater dem export --engine liggghts: spreading one layer (recoater dem recoat;\n\
         # docs/dem.md). {:.0}–{:.0} µm powder, layer {} µm, gap {} µm, {} mm/s, γ/γ0 = {}, seed {}.",
        psd.d_min_um,
        psd.d_max_um,
        p.layer_um,
        p.gap(),
        p.velocity_mm_s,
        p.contact.surface_energy_ratio,
        p.seed
    );
    preamble(
        &mut d,
        &c,
        &[
            ("blade", "blade.stl", blade_type),
            ("plate", "plate.stl", plate_type),
            ("supply", "supply.stl", plate_type),
        ],
    );
    let _ = writeln!(
        d,
        "run {settle_steps}\n\
         fix push all move/mesh mesh blade linear {v:e} 0 0\n\
         fix force_log all ave/time {sample_steps} 1 {sample_steps} f_blade[1] f_blade[2] f_blade[3] file {FORCES}\n\
         run {move_steps}\nunfix force_log\nunfix push\nrun {relax_steps}\n\
         write_dump all custom {FINAL_DUMP} id type x y z vx vy vz radius"
    );
    let record = ExportRecord {
        engine: "liggghts".into(),
        scenario: ExportedScenario::Recoat(*p),
        dt_s: c.dt,
        steps: settle_steps + move_steps + relax_steps,
        move_start_step: settle_steps,
        particles: fill.len(),
        classes: c.classes.clone(),
        cohesion_energy_density_j_m3: c.contact.cohesion,
    };
    let tile = g.width_m / 3.0;
    let x0 = g.blade_start_m;
    let files = vec![
        (
            "blade.stl",
            prism_stl(
                "blade",
                &outline(
                    x0 - g.blade_thickness_m,
                    x0,
                    g.gap_m,
                    blade_top,
                    p.blade.edge_radius_um * 1e-6,
                ),
                true,
                g.width_m,
                tile,
            ),
        ),
        (
            "plate.stl",
            prism_stl(
                "plate",
                &[[0.0, 0.0], [hi[0] - dmax, 0.0]],
                false,
                g.width_m,
                tile,
            ),
        ),
        (
            "supply.stl",
            prism_stl(
                "supply",
                &outline(lo[0] + 0.5 * dmax, 0.0, lo[2] + 0.5 * dmax, g.layer_m, 0.0),
                true,
                g.width_m,
                tile,
            ),
        ),
    ];
    write_run(dir, files, d, data, record)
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

/// What the import measured on a heap: the embedded run's `metrics.json`
/// fields, plus where they came from.
#[derive(Debug, Clone, Serialize)]
pub struct ImportedHeap {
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

/// What the import measured on a spread layer: the embedded run's
/// `metrics.json` fields, plus where they came from.
#[derive(Debug, Clone, Serialize)]
pub struct ImportedLayer {
    /// Always `liggghts`.
    pub engine: String,
    /// Mean packing fraction of the layer.
    pub packing_fraction_mean: f64,
    /// Its standard deviation along the layer.
    pub packing_fraction_std: f64,
    /// Surface roughness, µm.
    pub roughness_um: f64,
    /// Mean horizontal blade force, N/m.
    pub fx_mean_n_per_m: f64,
    /// RMS horizontal blade force, N/m.
    pub fx_rms_n_per_m: f64,
    /// Mean vertical blade force, N/m.
    pub fz_mean_n_per_m: f64,
    /// RMS vertical blade force, N/m.
    pub fz_rms_n_per_m: f64,
    /// Particles the run started with.
    pub particles: usize,
    /// Time steps.
    pub steps: u64,
    /// Time LIGGGHTS spent in its runs, s (0 without a log).
    pub wall_time_s: f64,
    /// Packing fraction of each volume along the window.
    pub packing_bins: Vec<f64>,
    /// The parameters run.
    pub params: RecoatParams,
    /// The blade force series; written as `forces.csv`.
    #[serde(skip)]
    pub series: Vec<dem::ForceSample>,
}

/// What an import measured.
#[derive(Debug, Clone)]
pub enum Imported {
    /// A heap.
    Repose(ImportedHeap),
    /// A spread layer.
    Recoat(ImportedLayer),
}

fn read(path: &Path) -> Result<String, LiggghtsError> {
    std::fs::read_to_string(path).map_err(|e| LiggghtsError::Input {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })
}

/// Reads an exported run's `scenario.json`, final dump (and the blade's
/// force log, `forces.txt`, of a spreading run; `log.liggghts` if present)
/// and measures it with the embedded run's code.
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
    if record.engine != "liggghts" {
        return Err(LiggghtsError::Input {
            path: rec_path,
            msg: format!("engine {:?}: expected liggghts", record.engine),
        });
    }
    let dump_path = dir.join(FINAL_DUMP);
    let dump = parse_dump(&read(&dump_path)?).map_err(|msg| LiggghtsError::Input {
        path: dump_path.clone(),
        msg,
    })?;
    let log = std::fs::read_to_string(dir.join("log.liggghts")).unwrap_or_default();
    match &record.scenario {
        ExportedScenario::Repose(p) => {
            let dmax = p.powder.fit().d_max_um * 1e-6;
            // Below the platform's top by more than 3 d_max a particle is
            // falling off (the embedded run removes it there).
            let active: Vec<bool> = dump.positions.iter().map(|q| q[2] >= -3.0 * dmax).collect();
            let heap = dem::repose::measure_heap(p, &dump.positions, &dump.radii, &active);
            Ok(Imported::Repose(ImportedHeap {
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
                params: *p,
                profile: heap.profile,
            }))
        }
        ExportedScenario::Recoat(p) => {
            let forces_path = dir.join(FORCES);
            let series = parse_forces(&read(&forces_path)?, p, &record).map_err(|msg| {
                LiggghtsError::Input {
                    path: forces_path.clone(),
                    msg,
                }
            })?;
            let active = vec![true; dump.positions.len()];
            let m = dem::recoat::measure_layer(p, &dump.positions, &dump.radii, &active, &series);
            Ok(Imported::Recoat(ImportedLayer {
                engine: "liggghts".into(),
                packing_fraction_mean: m.packing_fraction_mean,
                packing_fraction_std: m.packing_fraction_std,
                roughness_um: m.roughness_um,
                fx_mean_n_per_m: m.fx_mean_n_per_m,
                fx_rms_n_per_m: m.fx_rms_n_per_m,
                fz_mean_n_per_m: m.fz_mean_n_per_m,
                fz_rms_n_per_m: m.fz_rms_n_per_m,
                particles: record.particles,
                steps: record.steps,
                wall_time_s: wall_time_s(&log),
                packing_bins: m.packing_bins,
                params: *p,
                series,
            }))
        }
    }
}

/// The blade force log of `fix ave/time` (`# …` header lines, then `step
/// fx fy fz` in N on the whole blade, the particles' force on it) as the
/// embedded run's series: time since the blade started, its front's
/// position, and force per width with the embedded run's signs.
fn parse_forces(
    text: &str,
    p: &RecoatParams,
    record: &ExportRecord,
) -> Result<Vec<dem::ForceSample>, String> {
    let g = dem::recoat::RecoatGeometry::of(p);
    let v = p.velocity_mm_s * 1e-3;
    let mut out = Vec::new();
    for (no, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let f: Vec<f64> = line
            .split_whitespace()
            .map(|x| x.parse::<f64>().ok().filter(|v| v.is_finite()))
            .collect::<Option<Vec<f64>>>()
            .filter(|f| f.len() == 4)
            .ok_or_else(|| format!("line {}: expected `step fx fy fz`, got {line:?}", no + 1))?;
        let t = (f[0] - record.move_start_step as f64) * record.dt_s;
        out.push(dem::ForceSample {
            t_s: t,
            x_mm: (g.blade_start_m + v * t) * 1e3,
            fx_n_per_m: -f[1] / g.width_m,
            fz_n_per_m: f[3] / g.width_m,
        });
    }
    if out.is_empty() {
        return Err("no force samples".into());
    }
    Ok(out)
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
    fn meshes_are_tiled_finer_than_the_box_is_thin_and_keep_the_outline() {
        let pts = outline(-1e-4, 0.0, 2e-5, 1.2e-3, 1e-5);
        // Two quarter circles of 9 points and the two top corners.
        assert_eq!(pts.len(), 20);
        let (xs, zs): (Vec<f64>, Vec<f64>) = pts.iter().map(|p| (p[0], p[1])).unzip();
        let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
        let max = |v: &[f64]| v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        assert!((min(&xs) + 1e-4).abs() < 1e-12 && max(&xs).abs() < 1e-12);
        assert!((min(&zs) - 2e-5).abs() < 1e-12 && (max(&zs) - 1.2e-3).abs() < 1e-12);
        let w = 1.8e-4;
        let stl = prism_stl("b", &pts, true, w, w / 3.0);
        let v: Vec<[f64; 3]> = stl
            .lines()
            .filter_map(|l| l.strip_prefix("vertex "))
            .map(|l| {
                let x: Vec<f64> = l.split_whitespace().map(|t| t.parse().unwrap()).collect();
                [x[0], x[1], x[2]]
            })
            .collect();
        assert_eq!(v.len() % 3, 0);
        for t in v.chunks(3) {
            for (a, b) in [(0, 1), (1, 2), (2, 0)] {
                let d: f64 = (0..3)
                    .map(|k| (t[a][k] - t[b][k]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                // The diagonal of a square tile of side w/3.
                assert!(d <= 1.5 * w / 3.0, "edge {d:e}");
            }
            assert!(t.iter().all(|q| q[1] >= 0.0 && q[1] <= w));
        }
    }

    #[test]
    fn the_blade_force_log_becomes_the_embedded_runs_series() {
        let p = RecoatParams::default();
        let g = dem::recoat::RecoatGeometry::of(&p);
        let record = ExportRecord {
            engine: "liggghts".into(),
            scenario: ExportedScenario::Recoat(p),
            dt_s: 1e-6,
            steps: 100,
            move_start_step: 10,
            particles: 1,
            classes: Vec::new(),
            cohesion_energy_density_j_m3: [0.0; 2],
        };
        let text = "# Time-averaged data\n# TimeStep f_blade[1] f_blade[2] f_blade[3]\n\
                    20 -1e-5 0 2e-6\n30 -2e-5 0 0\n";
        let s = parse_forces(text, &p, &record).unwrap();
        assert_eq!(s.len(), 2);
        assert!((s[0].t_s - 1e-5).abs() < 1e-15);
        let v = p.velocity_mm_s * 1e-3;
        assert!((s[1].x_mm - (g.blade_start_m + v * 2e-5) * 1e3).abs() < 1e-12);
        assert!(
            (s[0].fx_n_per_m - 1e-5 / g.width_m).abs() < 1e-12,
            "against the travel"
        );
        assert!((s[0].fz_n_per_m - 2e-6 / g.width_m).abs() < 1e-12);
        assert_eq!(
            parse_forces("20 1 2\n", &p, &record).unwrap_err(),
            "line 1: expected `step fx fy fz`, got \"20 1 2\""
        );
        assert!(parse_forces("# only a header\n", &p, &record).is_err());
    }

    #[test]
    fn wall_time_is_read_from_the_log() {
        let log = "Loop time of 5.95 on 1 procs for 55190 steps with 353 atoms\nx\n\
                   Loop time of 0.5 on 1 procs for 15425 steps with 307 atoms\n";
        assert_eq!(wall_time_s(log), 6.45);
        assert_eq!(wall_time_s("nothing"), 0.0);
    }
}
