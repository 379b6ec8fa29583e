//! Force calibration benchmark on the simulated bridges: a thesis-style
//! calibration session (weights at p = −1, 0, +1, each reading 1 s), then
//! held-out combined loads at other positions, each read as one recorded
//! sample, recovered by the matrix calibration, by the thesis's combined
//! transfer functions and by the true response (the noise floor). Prints a
//! markdown table and writes `docs/img/force-recovered.svg`.
//!
//! Run: `cargo bench --bench force_accuracy`

use std::path::Path;
use std::time::Instant;

use plotters::prelude::*;
use recoater::force::Load;
use recoater::force::eval::{
    self, Comparison, FULL_SCALE_N, HeldOutLoad, MethodResult, SimSession,
};

/// Same seeds as `tests/force_accuracy.rs`.
const LOAD_SEED: u64 = 2026;
const SESSION_SEED: u64 = 7;
const LOADS: usize = 300;

fn row(name: &str, m: &MethodResult, floor: &MethodResult) {
    let pos = match (m.position_rms, m.position_max) {
        (Some(r), Some(x)) => format!("{r:.4} / {x:.4}"),
        _ => "—".into(),
    };
    println!(
        "| {name} | {:.2} | {:.2} | {:.3} | {:.3} / {:.3} | {pos} |",
        m.fx_rms_n * 1e3,
        m.fz_rms_n * 1e3,
        m.worst_rms_pct_fs(),
        m.fx_rms_n / floor.fx_rms_n,
        m.fz_rms_n / floor.fz_rms_n,
    );
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

type Panel<'a> = (&'a str, fn(&HeldOutLoad) -> f64, fn(&Load) -> f64);

fn plot(c: &Comparison, out: &Path) -> Result<(), Box<dyn std::error::Error>> {
    let root = SVGBackend::new(out, (1000, 860)).into_drawing_area();
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    title.titled(
        &format!(
            "Applied vs recovered force, {} held-out combined loads at positions ±(0.1…0.9), one 1 kS/s sample each",
            c.loads.len()
        ),
        ("sans-serif", 17),
    )?;
    let panels = body.split_evenly((2, 2));
    let matrix_colour = RGBColor(31, 90, 180);
    let thesis_colour = RGBColor(220, 90, 30);
    let axes: [Panel; 2] = [
        ("Fx (shear)", |l| l.fx_n, |r| r.fx_n),
        ("Fz (normal, down)", |l| l.fz_n, |r| r.fz_n),
    ];
    let lim = FULL_SCALE_N * 1.05;
    for (i, (name, applied, recovered)) in axes.iter().enumerate() {
        // Top: recovered against applied, with the identity line.
        let mut chart = ChartBuilder::on(&panels[i])
            .caption(format!("{name}: recovered vs applied"), ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(-lim..lim, -lim..lim)?;
        chart
            .configure_mesh()
            .light_line_style(TRANSPARENT)
            .x_desc("applied (N)")
            .y_desc("recovered (N)")
            .draw()?;
        chart
            .draw_series(LineSeries::new([(-lim, -lim), (lim, lim)], &BLACK))?
            .label("identity")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK));
        chart
            .draw_series(c.loads.iter().zip(&c.thesis.recovered).map(|(l, r)| {
                Cross::new((applied(l), recovered(r)), 3, thesis_colour.stroke_width(1))
            }))?
            .label("thesis: combined transfer function per axis")
            .legend(move |(x, y)| Cross::new((x + 10, y), 3, thesis_colour.stroke_width(1)));
        chart
            .draw_series(
                c.loads.iter().zip(&c.matrix.recovered).map(|(l, r)| {
                    Circle::new((applied(l), recovered(r)), 2, matrix_colour.filled())
                }),
            )?
            .label("matrix calibration (4 × 6)")
            .legend(move |(x, y)| Circle::new((x + 10, y), 3, matrix_colour.filled()));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .border_style(BLACK)
            .background_style(WHITE)
            .draw()?;

        // Bottom: the error, mN, against the applied force.
        let errs = |m: &MethodResult| -> Vec<(f64, f64)> {
            c.loads
                .iter()
                .zip(&m.recovered)
                .map(|(l, r)| (applied(l), (recovered(r) - applied(l)) * 1e3))
                .collect()
        };
        let (thesis_err, matrix_err) = (errs(&c.thesis), errs(&c.matrix));
        let emax = thesis_err
            .iter()
            .chain(&matrix_err)
            .fold(0.0f64, |m, e| m.max(e.1.abs()))
            * 1.1;
        let mut chart = ChartBuilder::on(&panels[i + 2])
            .caption(format!("{name}: error"), ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(-lim..lim, -emax..emax)?;
        chart
            .configure_mesh()
            .light_line_style(TRANSPARENT)
            .x_desc("applied (N)")
            .y_desc("recovered − applied (mN)")
            .draw()?;
        chart.draw_series(LineSeries::new([(-lim, 0.0), (lim, 0.0)], &BLACK))?;
        chart.draw_series(
            thesis_err
                .iter()
                .map(|&e| Cross::new(e, 3, thesis_colour.stroke_width(1))),
        )?;
        chart.draw_series(
            matrix_err
                .iter()
                .map(|&e| Circle::new(e, 2, matrix_colour.filled())),
        )?;
    }
    root.present()?;
    Ok(())
}

fn main() {
    let loads = eval::held_out_loads(LOADS, LOAD_SEED);
    let mut session = SimSession::new(SESSION_SEED);
    let c = eval::compare(&mut session, &loads);
    println!(
        "calibration: weights at p = −1, 0, +1, each reading {} decimated samples ({:.4} µV rms); \
         {} held-out combined loads, |F| 0.05–{FULL_SCALE_N} N, one decimated sample each ({:.4} µV rms)\n",
        session.cal_samples,
        session.noise_of_average_uv(session.cal_samples),
        loads.len(),
        session.noise_of_average_uv(session.held_out_samples),
    );
    println!(
        "| Method | Fx RMS mN | Fz RMS mN | worst RMS %FS | ratio to noise floor Fx / Fz | position RMS / max (loads above {} N) |",
        eval::PLACED_ABOVE_N
    );
    println!("|---|---|---|---|---|---|");
    row("matrix calibration (4 × 6)", &c.matrix, &c.noise_floor);
    row(
        &format!(
            "thesis: combined transfer functions ({:.2}, {:.2} µV/N)",
            c.thesis_normal_uv_per_n, c.thesis_shear_uv_per_n
        ),
        &c.thesis,
        &c.noise_floor,
    );
    row(
        "noise floor (true response)",
        &c.noise_floor,
        &c.noise_floor,
    );
    row(
        "ablation: matrix without p² terms (4 × 4)",
        &c.matrix_first_order,
        &c.noise_floor,
    );
    row(
        "ablation: matrix without cross-talk entries",
        &c.matrix_no_cross_talk,
        &c.noise_floor,
    );
    println!(
        "\nlargest errors, matrix: Fx {:.2} mN, Fz {:.2} mN; thesis: Fx {:.2} mN, Fz {:.2} mN; \
         {} loads above {} N, left unplaced by the matrix: {}",
        c.matrix.fx_max_n * 1e3,
        c.matrix.fz_max_n * 1e3,
        c.thesis.fx_max_n * 1e3,
        c.thesis.fz_max_n * 1e3,
        c.loads
            .iter()
            .filter(|l| l.magnitude_n() > eval::PLACED_ABOVE_N)
            .count(),
        eval::PLACED_ABOVE_N,
        c.matrix.unplaced
    );

    // Conversion throughput: the daemon converts every recorded sample.
    let rates: Vec<f64> = (0..3)
        .map(|_| {
            let t0 = Instant::now();
            for _ in 0..20 {
                for uv in &c.readings_uv {
                    std::hint::black_box(c.calibration.apply(*uv));
                }
            }
            (20 * c.readings_uv.len()) as f64 / t0.elapsed().as_secs_f64()
        })
        .collect();
    println!(
        "matrix conversion: median {:.0} samples/s of 3 runs of {}",
        median(rates),
        20 * c.readings_uv.len()
    );

    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/img/force-recovered.svg");
    match recoater::plot::register_font() {
        Ok(_) => match plot(&c, &out) {
            Ok(()) => println!("plot written to {}", out.display()),
            Err(e) => eprintln!("plot {}: {e}", out.display()),
        },
        Err(e) => eprintln!("no plot: {e}"),
    }
}
