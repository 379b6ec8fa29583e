//! The thesis's layer study (Figure 5.11) with the embedded DEM: packing
//! fraction and surface roughness of the spread layer against layer
//! thickness (1 to 4 d_max) for γ/γ0 ∈ {0, 0.25, 1, 4}, medium powder at the
//! thesis's reference velocity V0 = 10 mm/s, mean of
//! a few seeds. Prints a markdown table and writes
//! `docs/img/dem-layer-study.svg`.
//!
//! Run: `cargo bench --bench dem_layer_study` (about five minutes on two
//! cores; `DEM_STUDY_SEEDS` sets the seeds per point, default 2).

use std::path::Path;
use std::sync::Mutex;

use dem::{RecoatParams, run_recoat};
use plotters::prelude::*;

const GAMMAS: [f64; 4] = [0.0, 0.25, 1.0, 4.0];
const LAYERS_UM: [f64; 4] = [45.0, 90.0, 135.0, 180.0];

/// Mean and standard error of packing fraction and roughness at one point.
#[derive(Debug, Clone, Copy, Default)]
struct Point {
    phi: f64,
    phi_se: f64,
    rough_um: f64,
    rough_se: f64,
}

fn mean_se(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (m, 0.0);
    }
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, (var / n).sqrt())
}

fn plot(points: &[[Point; LAYERS_UM.len()]], out: &Path) -> Result<(), Box<dyn std::error::Error>> {
    let root = SVGBackend::new(out, (1000, 440)).into_drawing_area();
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(36);
    title.titled(
        "Spread layer vs layer thickness, medium powder (15–45 µm), V0 = 10 mm/s, embedded DEM",
        ("sans-serif", 17),
    )?;
    let (left, right) = body.split_horizontally(500);
    let colours = [
        RGBColor(31, 90, 180),
        RGBColor(40, 150, 70),
        RGBColor(220, 90, 30),
        RGBColor(150, 40, 150),
    ];
    type Get = fn(&Point) -> (f64, f64);
    let phi: Get = |p| (p.phi, p.phi_se);
    let rough: Get = |p| (p.rough_um, p.rough_se);
    // The roughness axis reaches past the highest error bar.
    let top = points
        .iter()
        .flatten()
        .map(|p| p.rough_um + p.rough_se)
        .fold(40.0f64, f64::max);
    let panels = [
        (&left, "packing fraction", phi, (0.0, 0.7)),
        (
            &right,
            "roughness (height std), µm",
            rough,
            (0.0, (top / 10.0).ceil() * 10.0),
        ),
    ];
    for (area, label, get, range) in panels {
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(30.0..195.0, range.0..range.1)?;
        chart
            .configure_mesh()
            .x_desc("layer thickness, µm (d_max = 45 µm)")
            .y_desc(label)
            .draw()?;
        for (g, (row, colour)) in GAMMAS.iter().zip(points.iter().zip(colours)) {
            let series: Vec<(f64, f64)> = LAYERS_UM
                .iter()
                .zip(row)
                .map(|(&t, p)| (t, get(p).0))
                .collect();
            chart
                .draw_series(LineSeries::new(series.clone(), colour.stroke_width(2)))?
                .label(format!("γ/γ0 = {g}"))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
                });
            chart.draw_series(
                series
                    .iter()
                    .map(|&(x, y)| Circle::new((x, y), 3, colour.filled())),
            )?;
            chart.draw_series(LAYERS_UM.iter().zip(row).map(|(&t, p)| {
                let (m, se) = get(p);
                PathElement::new(vec![(t, m - se), (t, m + se)], colour)
            }))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::LowerRight)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

fn main() {
    let seeds: u64 = std::env::var("DEM_STUDY_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let jobs: Vec<(usize, usize, u64)> = (0..GAMMAS.len())
        .flat_map(|g| (0..LAYERS_UM.len()).flat_map(move |l| (1..=seeds).map(move |s| (g, l, s))))
        .collect();
    let results = Mutex::new(Vec::new());
    let next = Mutex::new(0usize);
    let t0 = std::time::Instant::now();
    // One run per core, each single-threaded: the runs are independent.
    std::thread::scope(|scope| {
        for _ in 0..2 {
            scope.spawn(|| {
                loop {
                    let k = {
                        let mut n = next.lock().expect("lock");
                        *n += 1;
                        *n - 1
                    };
                    let Some(&(g, l, seed)) = jobs.get(k) else {
                        break;
                    };
                    let mut p = RecoatParams {
                        layer_um: LAYERS_UM[l],
                        window_mm: 0.3,
                        velocity_mm_s: 10.0,
                        seed,
                        ..RecoatParams::default()
                    };
                    p.contact.surface_energy_ratio = GAMMAS[g];
                    p.contact.wall_surface_energy_ratio = GAMMAS[g];
                    p.numerics.threads = 1;
                    let m = run_recoat(&p, |_| {}).expect("valid").metrics;
                    eprintln!(
                        "γ/γ0 {} layer {} seed {seed}: φ {:.3}, roughness {:.1} µm, {} particles, {:.0} s",
                        GAMMAS[g], LAYERS_UM[l], m.packing_fraction_mean, m.roughness_um, m.particles, m.wall_time_s
                    );
                    results
                        .lock()
                        .expect("lock")
                        .push((g, l, m.packing_fraction_mean, m.roughness_um));
                }
            });
        }
    });
    let results = results.into_inner().expect("lock");
    let mut points = [[Point::default(); LAYERS_UM.len()]; GAMMAS.len()];
    println!(
        "| layer µm | {} |",
        GAMMAS
            .map(|g| format!("γ/γ0 = {g}: φ, roughness µm"))
            .join(" | ")
    );
    println!("|---|{}", "---|".repeat(GAMMAS.len()));
    for (l, &t) in LAYERS_UM.iter().enumerate() {
        let mut cells = Vec::new();
        for (g, row) in points.iter_mut().enumerate() {
            let phi: Vec<f64> = results
                .iter()
                .filter(|r| r.0 == g && r.1 == l)
                .map(|r| r.2)
                .collect();
            let rough: Vec<f64> = results
                .iter()
                .filter(|r| r.0 == g && r.1 == l)
                .map(|r| r.3)
                .collect();
            let (phi, phi_se) = mean_se(&phi);
            let (rough_um, rough_se) = mean_se(&rough);
            row[l] = Point {
                phi,
                phi_se,
                rough_um,
                rough_se,
            };
            cells.push(format!(
                "{phi:.3} ± {phi_se:.3}, {rough_um:.1} ± {rough_se:.1}"
            ));
        }
        println!("| {t} | {} |", cells.join(" | "));
    }
    println!(
        "{} runs ({seeds} seeds per point) in {:.0} s",
        results.len(),
        t0.elapsed().as_secs_f64()
    );
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/img/dem-layer-study.svg");
    match recoater::plot::register_font() {
        Ok(_) => match plot(&points, &out) {
            Ok(()) => println!("plot written to {}", out.display()),
            Err(e) => eprintln!("plot {}: {e}", out.display()),
        },
        Err(e) => eprintln!("no plot: {e}"),
    }
}
