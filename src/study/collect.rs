//! A study's results gathered: `results.csv` (one row per task),
//! `summary.csv` (mean ± standard error per point) and the plots.

use std::collections::BTreeMap;
use std::path::Path;

use super::{PlotSpec, Progress, Study, StudyError, Task, TaskResult, value_text};
use crate::fsutil::write_atomic;

/// Writes `results.csv` (one row per task with a result), `summary.csv`
/// (mean and standard error per point) and the plots.
pub(super) fn collect(
    dir: &Path,
    study: &Study,
    tasks: &[Task],
    p: &Progress,
) -> Result<(), StudyError> {
    let keys: Vec<&String> = study.sweep.keys().collect();
    let io = |source: csv::Error| StudyError::Csv {
        dir: dir.into(),
        source,
    };
    let mut done = p.done.clone();
    done.sort_by_key(|r| r.task);
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut head: Vec<String> = vec!["task".into(), "point".into(), "seed".into()];
    head.extend(keys.iter().map(|k| k.to_string()));
    head.extend(study.metrics.iter().cloned());
    head.push("wall_time_s".into());
    w.write_record(&head).map_err(io)?;
    for r in &done {
        let mut row = vec![r.task.to_string(), r.point.to_string(), r.seed.to_string()];
        row.extend(
            keys.iter()
                .map(|k| r.params.get(*k).map(value_text).unwrap_or_default()),
        );
        row.extend(
            study
                .metrics
                .iter()
                .map(|m| r.metrics.get(m).map(|v| format!("{v}")).unwrap_or_default()),
        );
        row.push(format!("{:.3}", r.wall_time_s));
        w.write_record(&row).map_err(io)?;
    }
    write_atomic(
        &dir.join("results.csv"),
        &w.into_inner().expect("in memory"),
    )?;
    let points = summary(study, tasks, &done);
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut head: Vec<String> = vec!["point".into()];
    head.extend(keys.iter().map(|k| k.to_string()));
    head.push("n".into());
    for m in &study.metrics {
        head.push(format!("{m}_mean"));
        head.push(format!("{m}_stderr"));
    }
    w.write_record(&head).map_err(io)?;
    for s in &points {
        let mut row = vec![s.point.to_string()];
        row.extend(
            keys.iter()
                .map(|k| s.params.get(*k).map(value_text).unwrap_or_default()),
        );
        row.push(s.n.to_string());
        for m in &study.metrics {
            let (mean, se) = s.stats.get(m).copied().unwrap_or((f64::NAN, f64::NAN));
            row.push(format!("{mean}"));
            row.push(format!("{se}"));
        }
        w.write_record(&row).map_err(io)?;
    }
    write_atomic(
        &dir.join("summary.csv"),
        &w.into_inner().expect("in memory"),
    )?;
    for plot in &study.plots {
        plot_summary(&dir.join(&plot.file), study, plot, &points)?;
    }
    Ok(())
}

/// One point's summary.
#[derive(Debug, Clone)]
pub struct PointSummary {
    /// Point number.
    pub point: usize,
    /// Its swept parameters.
    pub params: BTreeMap<String, toml::Value>,
    /// Seeds with a result.
    pub n: usize,
    /// Mean and standard error of the mean per metric (NaN without
    /// results; standard error 0 with one).
    pub stats: BTreeMap<String, (f64, f64)>,
}

/// Mean ± standard error per point over its seeds.
pub fn summary(study: &Study, tasks: &[Task], done: &[TaskResult]) -> Vec<PointSummary> {
    let mut out: Vec<PointSummary> = Vec::new();
    for t in tasks.iter().filter(|t| t.seed == 1) {
        let rs: Vec<&TaskResult> = done.iter().filter(|r| r.point == t.point).collect();
        let mut stats = BTreeMap::new();
        for m in &study.metrics {
            let v: Vec<f64> = rs
                .iter()
                .filter_map(|r| r.metrics.get(m).copied())
                .collect();
            let n = v.len() as f64;
            let mean = v.iter().sum::<f64>() / n;
            let se = if v.len() > 1 {
                (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt()
            } else if v.len() == 1 {
                0.0
            } else {
                f64::NAN
            };
            stats.insert(m.clone(), (if v.is_empty() { f64::NAN } else { mean }, se));
        }
        out.push(PointSummary {
            point: t.point,
            params: t.params.clone(),
            n: rs.len(),
            stats,
        });
    }
    out
}

fn as_f64(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Integer(i) => Some(*i as f64),
        toml::Value::Float(f) => Some(*f),
        _ => None,
    }
}

/// The plot: one panel per metric, the metric's mean ± standard error
/// against `x`, one line per value of `lines`.
fn plot_summary(
    out: &Path,
    study: &Study,
    spec: &PlotSpec,
    points: &[PointSummary],
) -> Result<(), StudyError> {
    use plotters::prelude::*;
    crate::plot::register_font()?;
    // Lines: the values of `lines` (or one line), in file order.
    let mut groups: Vec<(String, Vec<&PointSummary>)> = Vec::new();
    for p in points {
        let label = spec
            .lines
            .as_ref()
            .and_then(|l| p.params.get(l))
            .map(value_text)
            .unwrap_or_default();
        match groups.iter_mut().find(|g| g.0 == label) {
            Some(g) => g.1.push(p),
            None => groups.push((label, vec![p])),
        }
    }
    let n = spec.metrics.len().max(1);
    let root = SVGBackend::new(out, (900, 360 * n as u32)).into_drawing_area();
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        root.fill(&WHITE)?;
        let panels = root.split_evenly((n, 1));
        let palette = [
            RGBColor(31, 95, 191),
            RGBColor(209, 73, 91),
            RGBColor(46, 125, 50),
            RGBColor(178, 106, 0),
            RGBColor(106, 27, 154),
            RGBColor(90, 90, 90),
        ];
        for (panel, metric) in panels.iter().zip(&spec.metrics) {
            let mut pts: Vec<(f64, f64, f64)> = Vec::new();
            for p in points {
                let (Some(x), Some(&(m, se))) =
                    (p.params.get(&spec.x).and_then(as_f64), p.stats.get(metric))
                else {
                    continue;
                };
                if m.is_finite() {
                    pts.push((x, m, se));
                }
            }
            let (x0, x1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
                (a.0.min(p.0), a.1.max(p.0))
            });
            let (y0, y1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
                (a.0.min(p.1 - p.2), a.1.max(p.1 + p.2))
            });
            let (x0, x1) = if x0.is_finite() {
                (x0, x1.max(x0 + 1e-9))
            } else {
                (0.0, 1.0)
            };
            let (y0, y1) = if y0.is_finite() {
                (y0, y1.max(y0 + 1e-9))
            } else {
                (0.0, 1.0)
            };
            let (dx, dy) = (0.05 * (x1 - x0), 0.08 * (y1 - y0));
            let title = if spec.title.is_empty() {
                study.name.clone()
            } else {
                spec.title.clone()
            };
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("{title}: {metric}"), ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d((x0 - dx)..(x1 + dx), (y0 - dy)..(y1 + dy))?;
            chart
                .configure_mesh()
                .x_desc(spec.x.as_str())
                .y_desc(format!("{metric} (mean ± s.e.)"))
                .draw()?;
            for (k, (label, group)) in groups.iter().enumerate() {
                let color = palette[k % palette.len()];
                let mut line: Vec<(f64, f64, f64)> = group
                    .iter()
                    .filter_map(|p| {
                        let x = p.params.get(&spec.x).and_then(as_f64)?;
                        let &(m, se) = p.stats.get(metric)?;
                        m.is_finite().then_some((x, m, se))
                    })
                    .collect();
                line.sort_by(|a, b| a.0.total_cmp(&b.0));
                let name = match &spec.lines {
                    Some(l) => format!("{l} = {label}"),
                    None => metric.clone(),
                };
                chart
                    .draw_series(LineSeries::new(
                        line.iter().map(|p| (p.0, p.1)),
                        color.stroke_width(2),
                    ))?
                    .label(name)
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2))
                    });
                chart.draw_series(line.iter().map(|p| {
                    ErrorBar::new_vertical(p.0, p.1 - p.2, p.1, p.1 + p.2, color.filled(), 6)
                }))?;
            }
            chart
                .configure_series_labels()
                .border_style(BLACK)
                .background_style(WHITE)
                .draw()?;
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| StudyError::Plot {
        path: out.into(),
        message: e.to_string(),
    })
}
