//! `recoater discrepancy DATASET --out DIR`: the discrepancy workflow on a
//! dataset directory (the workflow itself is [`crate::discrepancy`]).

use std::path::Path;

use super::Failure;

/// Runs `recoater discrepancy`.
///
/// # Errors
/// A [`Failure`]: exit code 2 for bad input, 1 otherwise, and the
/// workflow's message.
pub fn run(dataset: &Path, out: &Path, seed: u64) -> Result<String, Failure> {
    let shown = Shown::default();
    let r = crate::discrepancy::run_cmd_with(dataset, out, seed, &|p| shown.show(p));
    shown.finish();
    r.map_err(|e| Failure {
        code: if e.is_bad_input() { 2 } else { 1 },
        message: e.to_string(),
    })
}

/// The DEM runs of a powder dataset on standard error: a bar on a
/// terminal (as `recoater dem sweep` draws), else a line at the start and
/// at every tenth of the runs, so a log shows how far it is.
#[derive(Default)]
struct Shown {
    bar: std::sync::OnceLock<indicatif::ProgressBar>,
    /// The last tenth a line was printed for.
    tenth: std::sync::Mutex<Option<usize>>,
}

impl Shown {
    fn show(&self, p: &crate::discrepancy::Progress) {
        let bar = self.bar.get_or_init(|| {
            let b = indicatif::ProgressBar::new(p.total as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:30} {pos}/{len} DEM runs · {msg} · {elapsed} elapsed, ETA {eta}",
                )
                .expect("valid template"),
            );
            b
        });
        bar.set_position(p.done as u64);
        bar.set_message(p.current.clone());
        if !bar.is_hidden() {
            return;
        }
        let tenth = (10 * p.done).checked_div(p.total).unwrap_or(10);
        let mut last = self.tenth.lock().expect("progress lock");
        if *last != Some(tenth) {
            *last = Some(tenth);
            let eta = p
                .eta_s
                .map_or_else(String::new, |s| format!(", about {} left", fmt_secs(s)));
            eprintln!(
                "DEM runs {}/{} ({} from the cache), {} elapsed{eta}: {}",
                p.done,
                p.total,
                p.cached,
                fmt_secs(p.elapsed_s),
                p.current
            );
        }
    }

    fn finish(&self) {
        if let Some(b) = self.bar.get() {
            b.finish_and_clear();
        }
    }
}

fn fmt_secs(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s >= 3600 {
        format!("{} h {:02} min", s / 3600, s % 3600 / 60)
    } else if s >= 60 {
        format!("{} min {:02} s", s / 60, s % 60)
    } else {
        format!("{s} s")
    }
}
