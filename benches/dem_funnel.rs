//! The thesis's angle-of-repose experiment (5.5.1–5.5.3) with the embedded
//! DEM's funnel scenario: the angle against platform size for a few
//! surface energies, each point the mean of several seeds. Prints a
//! markdown table (flank angle and fixed-base angle, mean ± standard
//! error, the runs that did not complete, wall time) and writes the
//! convergence plot `docs/img/dem-funnel-convergence.svg` and every run
//! as a row of `target/dem-funnel.csv`.
//!
//! Run: `cargo bench --bench dem_funnel`. What it runs is set from the
//! environment:
//!
//! | variable | default | meaning |
//! |---|---|---|
//! | `FUNNEL_PLATFORMS_UM` | `600,1200` | platform sides, µm |
//! | `FUNNEL_GAMMAS` | `0.25,1,4` | γ/γ0 (the thesis's coarse, medium, fine powders as the medium distribution, Table 5.3) |
//! | `FUNNEL_POWDER` | `15-45` | sieve range |
//! | `FUNNEL_SEEDS` | `4` | seeds per point |
//! | `FUNNEL_OUTLET` | `0.4` | outlet as a fraction of the platform, at most 1 mm (the thesis's outlet on its 2.5 mm platform) |
//! | `FUNNEL_DEPTH_UM` | 6 d_max | slab depth; `0` runs the full square platform in 3-D |
//! | `FUNNEL_LIFT_MM_S` | `10` | funnel lift speed |
//! | `FUNNEL_PLOT` | `docs/img/dem-funnel-convergence.svg` | the plot (`-`: none; needs a TrueType font) |
//! | `FUNNEL_CSV` | — | table and plot from earlier runs' CSV, running nothing; several beds as `LABEL=PATH,LABEL=PATH` |
//!
//! Runs go one per core, each on one thread (results do not depend on the
//! thread count).

use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use dem::{Bed, FunnelParams, FunnelResult, SizeSpec, run_funnel};
use plotters::prelude::*;

fn env_list(name: &str, default: &str) -> Vec<f64> {
    std::env::var(name)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .map(|s| {
            s.trim()
                .parse()
                .unwrap_or_else(|_| panic!("{name}: {s:?} is not a number"))
        })
        .collect()
}

fn env_num(name: &str, default: f64) -> f64 {
    std::env::var(name).map_or(default, |s| {
        s.trim()
            .parse()
            .unwrap_or_else(|_| panic!("{name}: {s:?} is not a number"))
    })
}

fn mean_se(v: &[f64]) -> (f64, f64) {
    let v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    let n = v.len() as f64;
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (m, f64::NAN);
    }
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, (var / n).sqrt())
}

/// One point of the table: (bed, platform µm, γ/γ0) and its runs.
struct Point {
    /// The bed's label (`FUNNEL_CSV`'s `LABEL=`; empty for one bed).
    bed: String,
    platform_um: f64,
    gamma: f64,
    runs: Vec<FunnelResult>,
}

impl Point {
    fn angle(&self) -> (f64, f64) {
        mean_se(&self.runs.iter().map(|r| r.angle_deg).collect::<Vec<_>>())
    }
    fn steepest(&self) -> (f64, f64) {
        mean_se(&self.runs.iter().map(|r| r.steepest_deg).collect::<Vec<_>>())
    }
    fn base(&self) -> (f64, f64) {
        mean_se(
            &self
                .runs
                .iter()
                .map(|r| r.base_angle_deg)
                .collect::<Vec<_>>(),
        )
    }
}

fn plot(points: &[Point], gammas: &[f64], out: &Path) -> Result<(), Box<dyn std::error::Error>> {
    let root = SVGBackend::new(out, (1400, 460)).into_drawing_area();
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(36);
    title.titled(
        "Funnel angle of repose vs platform size, embedded DEM (mean ± standard error of the seeds; thesis dashed)",
        ("sans-serif", 17),
    )?;
    let panels = body.split_evenly((1, 3));
    let colours = [
        RGBColor(31, 90, 180),
        RGBColor(40, 150, 70),
        RGBColor(220, 90, 30),
        RGBColor(150, 40, 150),
    ];
    let mut beds: Vec<&str> = Vec::new();
    for p in points {
        if !beds.contains(&p.bed.as_str()) {
            beds.push(&p.bed);
        }
    }
    let x_max = points.iter().map(|p| p.platform_um).fold(0.0, f64::max) * 1.1e-3;
    type Get = fn(&Point) -> (f64, f64);
    let flank: Get = Point::angle;
    let steepest: Get = Point::steepest;
    let base: Get = Point::base;
    for (area, label, get) in [
        (&panels[0], "line through the flanks, degrees", flank),
        (
            &panels[1],
            "steepest slope (the thesis's measure), degrees",
            steepest,
        ),
        (&panels[2], "fixed-base angle, degrees", base),
    ] {
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..x_max, 0.0..90.0)?;
        chart
            .configure_mesh()
            .x_desc("platform side, mm")
            .y_desc(label)
            .draw()?;
        // The thesis's measured means (10 mm platform): 33°, 43°, 63°.
        for (k, thesis) in [33.0, 43.0, 63.0].into_iter().enumerate() {
            let c = colours[k % colours.len()];
            chart.draw_series(DashedLineSeries::new(
                [(0.0, thesis), (x_max, thesis)],
                4,
                4,
                c.mix(0.5).stroke_width(1),
            ))?;
        }
        for (b, bed) in beds.iter().enumerate() {
            for (k, &g) in gammas.iter().enumerate() {
                let c = colours[k % colours.len()];
                let line: Vec<(f64, f64, f64)> = points
                    .iter()
                    // A point whose every heap stayed incomplete has no
                    // angle of repose; the table still lists it.
                    .filter(|p| p.gamma == g && p.bed == *bed && p.runs.iter().any(|r| r.complete))
                    .map(|p| {
                        let (m, se) = get(p);
                        (
                            p.platform_um * 1e-3,
                            m,
                            if se.is_finite() { se } else { 0.0 },
                        )
                    })
                    .filter(|q| q.1.is_finite())
                    .collect();
                if line.is_empty() {
                    continue;
                }
                let name = if bed.is_empty() {
                    format!("γ/γ0 = {g}")
                } else {
                    format!("{bed}, γ/γ0 = {g}")
                };
                // Solid for the first bed, dashed, then dotted.
                let (dash, gap) = [(1000, 0), (8, 5), (2, 4)][b % 3];
                let xy: Vec<(f64, f64)> = line.iter().map(|q| (q.0, q.1)).collect();
                chart
                    .draw_series(DashedLineSeries::new(xy, dash, gap, c.stroke_width(2)))?
                    .label(name)
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 16, y)], c.stroke_width(2))
                    });
                chart.draw_series(line.iter().map(|&(x, m, se)| {
                    ErrorBar::new_vertical(x, m - se, m, m + se, c.filled(), 6)
                }))?;
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

/// The runs of an earlier CSV (`FUNNEL_CSV`), with what the table and the
/// plot use of each.
fn read_csv(path: &Path) -> Vec<FunnelResult> {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("FUNNEL_CSV {}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("FUNNEL_CSV: no column {name}"))
    };
    let cols = [
        "platform_um",
        "outlet_um",
        "gamma_ratio",
        "seed",
        "angle_deg",
        "base_angle_deg",
        "height_um",
        "complete",
        "particles",
        "particles_on_platform",
        "wall_time_s",
    ]
    .map(col);
    // Written since the steepest slope was measured; NaN in older files.
    let steepest = header.iter().position(|h| *h == "steepest_deg");
    lines
        .enumerate()
        .map(|(k, line)| {
            let f: Vec<&str> = line.split(',').collect();
            let num = |i: usize| -> f64 {
                f[cols[i]]
                    .parse()
                    .unwrap_or_else(|_| panic!("FUNNEL_CSV line {}: {line}", k + 2))
            };
            let mut params = FunnelParams {
                platform_um: num(0),
                outlet_um: num(1),
                seed: num(3) as u64,
                ..FunnelParams::default()
            };
            params.contact.surface_energy_ratio = num(2);
            FunnelResult {
                params,
                angle_deg: num(4),
                flanks_deg: Vec::new(),
                base_angle_deg: num(5),
                steepest_deg: steepest.and_then(|i| f[i].parse().ok()).unwrap_or(f64::NAN),
                steepest_flanks_deg: Vec::new(),
                steepest_at: Vec::new(),
                height_um: num(6),
                complete: f[cols[7]] == "true",
                settled: true,
                relaxed_ms: f64::NAN,
                particles: num(8) as usize,
                particles_on_platform: num(9) as usize,
                profile: Vec::new(),
                steps: 0,
                simulated_s: 0.0,
                wall_time_s: num(10),
            }
        })
        .collect()
}

/// `FUNNEL_CSV`: one CSV, or several as `LABEL=PATH,LABEL=PATH` (one bed
/// each, drawn as solid, dashed, dotted lines).
fn read_csvs(list: &str) -> Vec<(String, FunnelResult)> {
    list.split(',')
        .flat_map(|item| {
            let (label, path) = item.split_once('=').unwrap_or(("", item));
            read_csv(Path::new(path.trim()))
                .into_iter()
                .map(move |r| (label.trim().to_string(), r))
        })
        .collect()
}

fn main() {
    let platforms = env_list("FUNNEL_PLATFORMS_UM", "600,1200");
    let gammas = env_list("FUNNEL_GAMMAS", "0.25,1,4");
    let seeds = env_num("FUNNEL_SEEDS", 4.0) as u64;
    let outlet = env_num("FUNNEL_OUTLET", 0.4);
    let lift = env_num("FUNNEL_LIFT_MM_S", 10.0);
    let powder_name = std::env::var("FUNNEL_POWDER").unwrap_or_else(|_| "15-45".into());
    let powder = SizeSpec::parse_sieve(&powder_name).expect("FUNNEL_POWDER is a sieve range");
    let d_max = powder.fit().d_max_um;
    let depth = env_num("FUNNEL_DEPTH_UM", 6.0 * d_max);
    let bed = if depth > 0.0 {
        Bed::Slab { depth_um: depth }
    } else {
        Bed::Square
    };
    let mut jobs = Vec::new();
    for &l in &platforms {
        for &g in &gammas {
            for seed in 1..=seeds {
                let mut p = FunnelParams {
                    powder,
                    platform_um: l,
                    outlet_um: (outlet * l).min(1000.0),
                    bed,
                    lift_velocity_mm_s: lift,
                    seed,
                    ..FunnelParams::default()
                };
                p.contact.surface_energy_ratio = g;
                p.contact.wall_surface_energy_ratio = g;
                p.numerics.threads = 1;
                p.validate()
                    .unwrap_or_else(|e| panic!("{l} µm, γ/γ0 {g}: {e}"));
                jobs.push(p);
            }
        }
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    eprintln!(
        "{} funnel runs ({powder_name}, {bed:?}, lift {lift} mm/s) on {cores} cores",
        jobs.len()
    );
    let start = std::time::Instant::now();
    let next = AtomicUsize::new(0);
    let done: Mutex<Vec<(usize, String, FunnelResult)>> = Mutex::new(Vec::new());
    let from_csv = std::env::var("FUNNEL_CSV").ok();
    if let Some(list) = &from_csv {
        // Table and plot again from earlier runs' CSV; nothing runs.
        jobs.clear();
        *done.lock().unwrap() = read_csvs(list)
            .into_iter()
            .enumerate()
            .map(|(k, (label, r))| (k, label, r))
            .collect();
    }
    std::thread::scope(|s| {
        for _ in 0..cores.min(jobs.len()) {
            s.spawn(|| {
                loop {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    let Some(p) = jobs.get(k) else { break };
                    let r = run_funnel(p, |_| {}).expect("validated");
                    eprintln!(
                        "{:>6.0} µm γ/γ0 {:<4} seed {}: flank {:5.1}°, base {:5.1}°, {}, {} particles, {:.0} s",
                        p.platform_um,
                        p.contact.surface_energy_ratio,
                        p.seed,
                        r.angle_deg,
                        r.base_angle_deg,
                        if r.complete { "complete" } else { "INCOMPLETE" },
                        r.particles,
                        r.wall_time_s
                    );
                    done.lock().unwrap().push((k, String::new(), r));
                }
            });
        }
    });
    let wall = start.elapsed().as_secs_f64();
    let mut done = done.into_inner().unwrap();
    done.sort_by_key(|(k, _, _)| *k);
    let mut points: Vec<Point> = Vec::new();
    for (_, bed, r) in done {
        let (l, g) = (r.params.platform_um, r.params.contact.surface_energy_ratio);
        match points
            .iter_mut()
            .find(|p| p.bed == bed && p.platform_um == l && p.gamma == g)
        {
            Some(p) => p.runs.push(r),
            None => points.push(Point {
                bed,
                platform_um: l,
                gamma: g,
                runs: vec![r],
            }),
        }
    }
    let mut csv = String::from(
        "platform_um,outlet_um,gamma_ratio,seed,angle_deg,base_angle_deg,height_um,complete,particles,particles_on_platform,wall_time_s,steepest_deg\n",
    );
    for p in &points {
        for r in &p.runs {
            csv.push_str(&format!(
                "{},{},{},{},{:.3},{:.3},{:.1},{},{},{},{:.1},{:.3}\n",
                p.platform_um,
                r.params.outlet_um,
                p.gamma,
                r.params.seed,
                r.angle_deg,
                r.base_angle_deg,
                r.height_um,
                r.complete,
                r.particles,
                r.particles_on_platform,
                r.wall_time_s,
                r.steepest_deg
            ));
        }
    }
    let csv_path = match &from_csv {
        Some(list) => Path::new(list).to_path_buf(),
        None => {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/dem-funnel.csv");
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).expect("target directory");
            }
            std::fs::write(&path, csv).expect("csv written");
            path
        }
    };
    println!(
        "| bed | platform µm | outlet µm | γ/γ0 | flank angle ° | steepest slope ° | fixed-base angle ° | incomplete | particles | wall s (mean per run, one core) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for p in &points {
        let (a, ase) = p.angle();
        let (st, stse) = p.steepest();
        let (b, bse) = p.base();
        let n = p.runs.len() as f64;
        println!(
            "| {} | {:.0} | {:.0} | {} | {a:.1} ± {ase:.1} | {st:.1} ± {stse:.1} | {b:.1} ± {bse:.1} | {}/{} | {:.0} | {:.0} |",
            if p.bed.is_empty() { "-" } else { &p.bed },
            p.platform_um,
            p.runs[0].params.outlet_um,
            p.gamma,
            p.runs.iter().filter(|r| !r.complete).count(),
            p.runs.len(),
            p.runs.iter().map(|r| r.particles as f64).sum::<f64>() / n,
            p.runs.iter().map(|r| r.wall_time_s).sum::<f64>() / n,
        );
    }
    println!(
        "\n{} runs in {wall:.0} s on {cores} cores; every run in {}",
        points.iter().map(|p| p.runs.len()).sum::<usize>(),
        csv_path.display()
    );
    let plot_path = std::env::var("FUNNEL_PLOT")
        .unwrap_or_else(|_| "docs/img/dem-funnel-convergence.svg".into());
    if plot_path != "-" {
        let out = Path::new(env!("CARGO_MANIFEST_DIR")).join(plot_path);
        match recoater::plot::register_font() {
            Ok(_) => match plot(&points, &gammas, &out) {
                Ok(()) => println!("plot: {}", out.display()),
                Err(e) => eprintln!("plot {}: {e}", out.display()),
            },
            Err(e) => eprintln!("no plot: {e}"),
        }
    }
}
