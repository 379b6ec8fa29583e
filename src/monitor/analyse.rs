//! The monitor's arithmetic: a layer's trace binned along the travel, the
//! expected drag learnt from the print's first layers, and each class's
//! test against it.

use std::sync::Arc;
use std::time::Instant;

use rustfft::FftPlanner;
use rustfft::num_complex::Complex;

use super::{Event, Hop, LayerReport, MonitorSettings, ShortFeed, Verdict};
use crate::trace::TraceRow;

/// Widths, in bins, of the stretches a contact is searched over.
const WIDTHS: [usize; 6] = [1, 2, 4, 8, 16, 32];

/// Most events reported per layer.
const MAX_EVENTS: usize = 8;

/// One layer's trace reduced to what the monitor compares.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerFeatures {
    /// Mean shear force per bin over the build platform, N (NaN: empty bin).
    fx: Vec<f64>,
    /// Mean normal force per bin, N.
    fz: Vec<f64>,
    /// Mean of normal force × load position per bin, N (NaN without a
    /// position).
    moment: Vec<f64>,
    /// Time the blade spent in each bin, s.
    dwell_s: Vec<f64>,
    /// The empty blade's shear force (mean, and standard deviation of one
    /// row), N, from the travel before the supply platform.
    empty_fx: (f64, f64),
    /// Rows over the build platform: time, bin, normal force.
    rows: Vec<(f64, usize, f64)>,
    /// Mean time between rows, s.
    dt_s: f64,
}

fn mean(v: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (s, n) = v
        .into_iter()
        .fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Standard deviation from the median absolute deviation (Gaussian
/// consistent), robust against the odd outlier.
fn robust_sd(v: &[f64]) -> f64 {
    let mut a: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    let m = median(&mut a);
    let mut d: Vec<f64> = a.iter().map(|x| (x - m).abs()).collect();
    1.4826 * median(&mut d)
}

impl LayerFeatures {
    /// Bins the outbound pass of `rows` (up to the farthest point of the
    /// travel) over the build platform.
    pub fn from_rows(rows: &[TraceRow], s: &MonitorSettings) -> Self {
        let n = (((s.build_end_mm - s.build_start_mm) / s.bin_mm).ceil() as usize).max(1);
        let far = rows
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.x_mm.total_cmp(&b.1.x_mm))
            .map_or(0, |(i, _)| i);
        let out = &rows[..(far + 1).min(rows.len())];
        let mut sum = vec![[0.0f64; 5]; n];
        let mut empty = Vec::new();
        let mut build_rows = Vec::new();
        let mut prev_x = f64::NEG_INFINITY;
        for r in out {
            // Only rows moving forward: the powder loads the blade then.
            let forward = r.x_mm > prev_x;
            prev_x = prev_x.max(r.x_mm);
            if !forward {
                continue;
            }
            if r.x_mm < s.supply_start_mm - 2.0 && r.x_mm > s.supply_start_mm - 40.0 {
                empty.push(r.fx_n);
            }
            if r.x_mm < s.build_start_mm || r.x_mm >= s.build_end_mm {
                continue;
            }
            let b = (((r.x_mm - s.build_start_mm) / s.bin_mm) as usize).min(n - 1);
            let e = &mut sum[b];
            e[0] += 1.0;
            e[1] += r.fx_n;
            e[2] += r.fz_n;
            if let Some(p) = r.position {
                e[3] += r.fz_n * p;
                e[4] += 1.0;
            }
            build_rows.push((r.t_s, b, r.fz_n));
        }
        let dt_s = if out.len() > 1 {
            (out[out.len() - 1].t_s - out[0].t_s) / (out.len() - 1) as f64
        } else {
            1e-3
        };
        let per = |k: usize| -> Vec<f64> {
            sum.iter()
                .map(|e| if e[0] > 0.0 { e[k] / e[0] } else { f64::NAN })
                .collect()
        };
        let moment = sum
            .iter()
            .map(|e| if e[4] > 0.0 { e[3] / e[4] } else { f64::NAN })
            .collect();
        let empty_mean = mean(empty.iter().copied()).unwrap_or(0.0);
        let empty_sd = if empty.len() > 3 {
            robust_sd(&empty)
        } else {
            0.0
        };
        Self {
            fx: per(1),
            fz: per(2),
            moment,
            dwell_s: sum.iter().map(|e| e[0] * dt_s).collect(),
            empty_fx: (empty_mean, empty_sd),
            rows: build_rows,
            dt_s: dt_s.max(1e-6),
        }
    }

    fn bins(&self) -> usize {
        self.fx.len()
    }
}

/// What the first layers taught: the expected drag per bin and its noise.
#[derive(Debug, Clone)]
struct Baseline {
    fx: Vec<f64>,
    fz: Vec<f64>,
    moment: Vec<f64>,
    /// How much of a shear-force fluctuation of the powder shows in the
    /// normal force (the blade's wall friction): taken out of the normal
    /// force's excess, so that the heap's own avalanches do not count as
    /// contacts.
    beta: f64,
    /// Noise of the normal force's excess per bin (after `beta`), N.
    sd_fz: Vec<f64>,
    /// Noise of the normal force per bin before `beta`, median over the
    /// platform, N: how much a contact's peak can move by itself.
    sd_peak: f64,
    /// Standard deviation of the stretch sums of `z` per width in WIDTHS.
    sd_width: [f64; WIDTHS.len()],
    /// Scatter of the learnt layers' drag ratio.
    sd_scale: f64,
}

/// A place where contacts have been seen.
#[derive(Debug, Clone, Copy)]
struct Site {
    x_mm: f64,
    y: Option<f64>,
    last_layer: u32,
    peak_fz_n: f64,
    seen: u32,
}

/// One print's monitor: learns, then judges each layer.
#[derive(Debug, Clone)]
pub struct PrintMonitor {
    settings: Arc<MonitorSettings>,
    learning: Vec<LayerFeatures>,
    baseline: Option<Baseline>,
    sites: Vec<Site>,
    /// The last report, for revising a contact into debris.
    last: Option<LayerReport>,
}

/// The ratio of a layer's drag to the expected drag, over bins where the
/// expected drag is well above zero and before `end`.
fn scale_of(f: &LayerFeatures, base: &[f64], end: usize) -> Option<f64> {
    let top = base
        .iter()
        .take(end)
        .copied()
        .filter(|b| b.is_finite())
        .fold(0.0f64, f64::max);
    let mut r: Vec<f64> = (0..end.min(f.bins()))
        .filter(|&i| base[i].is_finite() && base[i] > 0.2 * top && f.fx[i].is_finite())
        .map(|i| f.fx[i] / base[i])
        .collect();
    (r.len() >= 4).then(|| median(&mut r))
}

/// Sums of `z` over each stretch of `w` bins (NaN bins count as 0), the
/// stretch starting at each index.
fn stretch_sums(z: &[f64], w: usize) -> Vec<f64> {
    if z.len() < w {
        return Vec::new();
    }
    let clean: Vec<f64> = z
        .iter()
        .map(|v| if v.is_finite() { *v } else { 0.0 })
        .collect();
    let mut s: f64 = clean[..w].iter().sum();
    let mut out = vec![s];
    for i in w..clean.len() {
        s += clean[i] - clean[i - w];
        out.push(s);
    }
    out
}

impl PrintMonitor {
    /// A monitor for a print with `settings`.
    pub fn new(settings: Arc<MonitorSettings>) -> Self {
        Self {
            settings,
            learning: Vec::new(),
            baseline: None,
            sites: Vec::new(),
            last: None,
        }
    }

    /// The settings in use.
    pub fn settings(&self) -> &MonitorSettings {
        &self.settings
    }

    /// Where the heap ran out, as a bin index, if it did before the end.
    fn run_out(&self, f: &LayerFeatures) -> Option<usize> {
        let n = f.bins();
        let s = &self.settings;
        // The level the drag is expected at each bin.
        let expected: Vec<f64> = match &self.baseline {
            Some(b) => b.fx.clone(),
            None => {
                let head = (n / 5).max(1);
                let mut v: Vec<f64> = f.fx[..head]
                    .iter()
                    .copied()
                    .filter(|x| x.is_finite())
                    .collect();
                vec![median(&mut v).max(0.0); n]
            }
        };
        let (e_mean, e_sd) = f.empty_fx;
        // From the end backwards, windows of `short_feed_min_mm` (at least
        // 4 bins): the blade runs empty where a window's mean drag is below
        // `empty_fraction` of the expected drag there (plus three standard
        // errors of its mean), and the whole stretch to the end is
        // significantly below the expected (five standard errors).
        let w = ((s.short_feed_min_mm / s.bin_mm).ceil() as usize).clamp(4, n);
        let window = |i: usize| {
            let (mut sum_f, mut sum_e, mut rows) = (0.0, 0.0, 0.0);
            // Near the end the window is the last full one.
            let i = i.min(n - w);
            let bins = i..i + w;
            for ((fx, e), d) in f.fx[bins.clone()]
                .iter()
                .zip(&expected[bins.clone()])
                .zip(&f.dwell_s[bins])
            {
                let r = d / f.dt_s;
                if fx.is_finite() && r > 0.0 {
                    sum_f += fx * r;
                    sum_e += e * r;
                    rows += r;
                }
            }
            (sum_f, sum_e, rows)
        };
        let (mut tot_f, mut tot_e, mut tot_rows) = (0.0, 0.0, 0.0);
        let mut start = n;
        for i in (0..n).rev() {
            let (wf, we, wr) = window(i);
            if wr < 1.0 {
                start = i;
                continue;
            }
            let got = wf / wr - e_mean;
            let want = (we / wr - e_mean).max(0.0);
            if got > s.empty_fraction * want + 3.0 * e_sd / wr.sqrt() {
                break;
            }
            let r = f.dwell_s[i] / f.dt_s;
            if f.fx[i].is_finite() {
                tot_f += f.fx[i] * r;
                tot_e += expected[i] * r;
                tot_rows += r;
            }
            start = i;
        }
        if start < n && tot_rows > 0.0 {
            let got = tot_f / tot_rows - e_mean;
            let want = tot_e / tot_rows - e_mean;
            if want - got <= 5.0 * e_sd / tot_rows.sqrt() {
                return None;
            }
            // The heap thins out before it is gone: the drag falls about
            // linearly to the empty level. The run-out is the corner of a
            // hinge (a falling line, then the empty level) fitted to the
            // bins around the first window at the empty level.
            let level = (start..n).find(|&i| {
                let (wf, _, wr) = window(i);
                wr >= 1.0 && wf / wr - e_mean <= 3.0 * e_sd / wr.sqrt()
            });
            if let Some(at) = level {
                return Some(self.hinge(f, at, e_mean).max(start));
            }
        }
        (start < n).then_some(start)
    }

    /// The corner of `fx ≈ e + a·(x0 − x)⁺` fitted by least squares to the
    /// bins from 40 mm before `at` to 20 mm after it, `x0` on the bin grid
    /// and the slope `a ≥ 0` free: where a thinning heap ran out.
    fn hinge(&self, f: &LayerFeatures, at: usize, e: f64) -> usize {
        let s = &self.settings;
        let per_mm = 1.0 / s.bin_mm;
        let lo = at.saturating_sub((40.0 * per_mm) as usize);
        let hi = (at + (20.0 * per_mm) as usize).min(f.bins());
        let bins: Vec<(f64, f64)> = (lo..hi)
            .filter(|&i| f.fx[i].is_finite())
            .map(|i| (i as f64, f.fx[i] - e))
            .collect();
        let mut best = (f64::INFINITY, at);
        for x0 in lo..hi {
            let x0f = x0 as f64;
            let (mut sgy, mut sgg) = (0.0, 0.0);
            for &(x, y) in &bins {
                let g = (x0f - x).max(0.0);
                sgy += g * y;
                sgg += g * g;
            }
            let a = if sgg > 0.0 { (sgy / sgg).max(0.0) } else { 0.0 };
            let sse: f64 = bins
                .iter()
                .map(|&(x, y)| (y - a * (x0f - x).max(0.0)).powi(2))
                .sum();
            if sse < best.0 {
                best = (sse, x0);
            }
        }
        best.1
    }

    /// Learns the expected drag from the layers kept so far.
    fn learn(&mut self) {
        let layers = &self.learning;
        let k = layers.len();
        let n = layers[0].bins();
        let med = |get: &dyn Fn(&LayerFeatures) -> &Vec<f64>, i: usize| {
            let mut v: Vec<f64> = layers
                .iter()
                .map(|l| get(l)[i])
                .filter(|x| x.is_finite())
                .collect();
            median(&mut v)
        };
        let fx: Vec<f64> = (0..n).map(|i| med(&|l| &l.fx, i)).collect();
        let fz: Vec<f64> = (0..n).map(|i| med(&|l| &l.fz, i)).collect();
        let moment: Vec<f64> = (0..n).map(|i| med(&|l| &l.moment, i)).collect();
        // Each layer against the mean of the others, after its own drag
        // ratio: the noise a new layer shows against the baseline.
        let inflate = ((k as f64 - 1.0) / k as f64).sqrt();
        let scales: Vec<f64> = layers
            .iter()
            .map(|l| scale_of(l, &fx, n).unwrap_or(1.0))
            .collect();
        let loo = |get: &dyn Fn(&LayerFeatures) -> &Vec<f64>| -> Vec<Vec<f64>> {
            (0..k)
                .map(|j| {
                    (0..n)
                        .map(|i| {
                            let others = mean(
                                (0..k)
                                    .filter(|&o| o != j)
                                    .map(|o| get(&layers[o])[i] / scales[o])
                                    .filter(|x| x.is_finite()),
                            );
                            match others {
                                Some(m) => (get(&layers[j])[i] - scales[j] * m) * inflate,
                                None => f64::NAN,
                            }
                        })
                        .collect()
                })
                .collect()
        };
        let res_z = loo(&|l| &l.fz);
        let res_x = loo(&|l| &l.fx);
        let (mut sxz, mut sxx) = (0.0, 0.0);
        for (rz, rx) in res_z.iter().zip(&res_x) {
            for (z, x) in rz.iter().zip(rx) {
                if z.is_finite() && x.is_finite() {
                    sxz += z * x;
                    sxx += x * x;
                }
            }
        }
        let beta = if sxx > 0.0 {
            (sxz / sxx).clamp(0.0, 0.7)
        } else {
            0.0
        };
        let sd_peak = {
            let all: Vec<f64> = res_z.iter().flatten().copied().collect();
            robust_sd(&all)
        };
        let resid: Vec<Vec<f64>> = res_z
            .iter()
            .zip(&res_x)
            .map(|(rz, rx)| rz.iter().zip(rx).map(|(z, x)| z - beta * x).collect())
            .collect();
        let sd_fz: Vec<f64> = (0..n)
            .map(|i| {
                let lo = i.saturating_sub(10);
                let hi = (i + 11).min(n);
                let pool: Vec<f64> = resid
                    .iter()
                    .flat_map(|r| r[lo..hi].iter().copied())
                    .collect();
                robust_sd(&pool)
            })
            .collect();
        let floor = {
            let mut v: Vec<f64> = sd_fz
                .iter()
                .copied()
                .filter(|x| x.is_finite() && *x > 0.0)
                .collect();
            (median(&mut v) * 0.2).max(1e-9)
        };
        let sd_fz: Vec<f64> = sd_fz
            .iter()
            .map(|s| if s.is_finite() { s.max(floor) } else { floor })
            .collect();
        let mut sd_width = [1.0; WIDTHS.len()];
        for (w_i, &w) in WIDTHS.iter().enumerate() {
            let pool: Vec<f64> = resid
                .iter()
                .flat_map(|r| {
                    let z: Vec<f64> = r.iter().zip(&sd_fz).map(|(r, s)| r / s).collect();
                    stretch_sums(&z, w)
                })
                .collect();
            let sd = robust_sd(&pool);
            sd_width[w_i] = if sd.is_finite() && sd > 0.0 {
                sd
            } else {
                (w as f64).sqrt()
            };
        }
        let loo_scales: Vec<f64> = (0..k)
            .map(|j| {
                let others: Vec<&LayerFeatures> =
                    (0..k).filter(|&o| o != j).map(|o| &layers[o]).collect();
                let base: Vec<f64> = (0..n)
                    .map(|i| {
                        mean(others.iter().map(|l| l.fx[i]).filter(|x| x.is_finite()))
                            .unwrap_or(f64::NAN)
                    })
                    .collect();
                scale_of(&layers[j], &base, n).unwrap_or(1.0)
            })
            .collect();
        let sd_scale = {
            let m = mean(loo_scales.iter().copied()).unwrap_or(1.0);
            let var =
                loo_scales.iter().map(|s| (s - m).powi(2)).sum::<f64>() / (k as f64 - 1.0).max(1.0);
            var.sqrt()
        };
        self.baseline = Some(Baseline {
            fx,
            fz,
            moment,
            beta,
            sd_fz,
            sd_peak,
            sd_width,
            sd_scale,
        });
    }

    /// Judges layer `layer`. Returns its report and, when this layer shows
    /// that a contact of the layer before did not come back, that layer's
    /// report revised (the contact is then debris).
    pub fn analyse(&mut self, layer: u32, f: LayerFeatures) -> (LayerReport, Option<LayerReport>) {
        let started = Instant::now();
        let s = Arc::clone(&self.settings);
        let n = f.bins();
        let run_out = self.run_out(&f);
        let covered_end = run_out.unwrap_or(n);
        let short_feed = run_out.and_then(|i| {
            let x = s.build_start_mm + i as f64 * s.bin_mm;
            let uncovered = s.build_end_mm - x;
            (uncovered >= s.short_feed_min_mm).then_some(ShortFeed {
                x_mm: x,
                uncovered_mm: uncovered,
            })
        });
        let drag_n = mean(
            f.fx[..covered_end]
                .iter()
                .copied()
                .filter(|x| x.is_finite()),
        )
        .unwrap_or(0.0);
        let mut report = LayerReport {
            layer,
            verdict: Verdict::Ok,
            classes: Vec::new(),
            learning: self.baseline.is_none(),
            drag_n,
            drag_ratio: None,
            short_feed,
            events: Vec::new(),
            hopping: None,
            bins: [s.build_start_mm, s.bin_mm],
            residual_mn: vec![None; n],
            cost_ms: 0.0,
        };
        let Some(base) = self.baseline.clone().filter(|b| b.fx.len() == n) else {
            // Learning: keep layers that covered the platform.
            if short_feed.is_none() {
                self.learning.push(f);
                if self.learning.len() >= s.learn_layers as usize {
                    self.learn();
                }
            }
            report.classify(false);
            report.cost_ms = started.elapsed().as_secs_f64() * 1e3;
            self.last = Some(report.clone());
            return (report, None);
        };
        let scale = scale_of(&f, &base.fx, covered_end).unwrap_or(1.0);
        report.drag_ratio = Some(scale);
        // Both forces against the learnt ones, scaled by the layer's drag
        // ratio.
        let rz: Vec<f64> = (0..n)
            .map(|i| {
                if i < covered_end {
                    f.fz[i] - scale * base.fz[i]
                } else {
                    f64::NAN
                }
            })
            .collect();
        let rx: Vec<f64> = (0..n)
            .map(|i| {
                if i < covered_end {
                    f.fx[i] - scale * base.fx[i]
                } else {
                    f64::NAN
                }
            })
            .collect();
        // The drag's own moment where the learnt layers could not place it
        // is taken as central.
        let rm: Vec<f64> = (0..n)
            .map(|i| {
                let b = if base.moment[i].is_finite() {
                    base.moment[i]
                } else {
                    0.0
                };
                f.moment[i] - scale * b
            })
            .collect();
        // A new layer differs from the median of k learnt ones by its own
        // noise and the median's (variance π/2k of one layer's); the
        // avalanches' part of the noise grows with the drag.
        let k = s.learn_layers as f64;
        let inflate = (1.0 + std::f64::consts::PI / (2.0 * k)).sqrt() * scale.max(1.0);
        report.hopping = self.hopping(&f, &base, scale, covered_end);
        let rz = match report.hopping {
            // The oscillation taken out before contacts are looked for.
            Some(h) => self.without_line(&f, &base, scale, covered_end, h),
            None => rz,
        };
        // What the drag's own fluctuations do not explain, less its median
        // over the platform: an offset common to the whole layer (the load
        // position, and with it the calibration's reading, drifts with the
        // blade's creep) is not a contact.
        let u: Vec<f64> = (0..n)
            .map(|i| {
                let dx = if rx[i].is_finite() { rx[i] } else { 0.0 };
                rz[i] - base.beta * dx
            })
            .collect();
        let offset = {
            let mut v: Vec<f64> = u.iter().copied().filter(|x| x.is_finite()).collect();
            let m = median(&mut v);
            if m.is_finite() { m } else { 0.0 }
        };
        let rz: Vec<f64> = rz.iter().map(|r| r - offset).collect();
        for (out, r) in report.residual_mn.iter_mut().zip(&rz) {
            if r.is_finite() {
                *out = Some((r * 1e5).round() / 100.0);
            }
        }
        let z: Vec<f64> = (0..n)
            .map(|i| (u[i] - offset) / (base.sd_fz[i] * inflate))
            .collect();
        // A layer noisier all along than the learnt ones (what is left of a
        // hopping line, vibration) is judged against its own noise.
        let own = robust_sd(&z);
        let z: Vec<f64> = if own > 1.0 {
            z.iter().map(|v| v / own).collect()
        } else {
            z
        };
        report.events = self.events(&f, &z, &rz, &rx, &rm, &base);
        let drift = short_feed.is_none()
            && (scale - 1.0).abs() > s.drift_fraction
            && (scale - 1.0).abs() > s.drift_sigma * base.sd_scale;
        // A peak must rise by more than the noise could move it to count
        // as growing.
        let revised = self.track(layer, &mut report.events, 3.0 * base.sd_peak * inflate);
        report.classify(drift);
        report.cost_ms = started.elapsed().as_secs_f64() * 1e3;
        self.last = Some(report.clone());
        (report, revised)
    }

    /// Contacts: stretches where the normal force's excess is significant.
    fn events(
        &self,
        f: &LayerFeatures,
        z: &[f64],
        rz: &[f64],
        rx: &[f64],
        rm: &[f64],
        base: &Baseline,
    ) -> Vec<Event> {
        let s = &self.settings;
        let n = z.len();
        let mut masked = vec![false; n];
        let sums: Vec<Vec<f64>> = WIDTHS.iter().map(|&w| stretch_sums(z, w)).collect();
        let mut out = Vec::new();
        while out.len() < MAX_EVENTS {
            let mut best: Option<(f64, usize, usize)> = None;
            for (w_i, &w) in WIDTHS.iter().enumerate() {
                for (i, v) in sums[w_i].iter().enumerate() {
                    if masked[i..i + w].iter().any(|m| *m) {
                        continue;
                    }
                    let score = v / base.sd_width[w_i];
                    if best.is_none_or(|b| score > b.0) {
                        best = Some((score, i, w));
                    }
                }
            }
            let Some((score, i, w)) = best else { break };
            if score < s.event_sigma {
                break;
            }
            for m in &mut masked[i.saturating_sub(w)..(i + 2 * w).min(n)] {
                *m = true;
            }
            let bins = i..i + w;
            let pos: Vec<usize> = bins.clone().filter(|&b| rz[b] > 0.0).collect();
            let peak_fz = pos.iter().map(|&b| rz[b]).fold(0.0f64, f64::max);
            if peak_fz < s.event_min_n {
                continue;
            }
            let total: f64 = pos.iter().map(|&b| rz[b]).sum();
            let centre =
                pos.iter().map(|&b| rz[b] * (b as f64 + 0.5)).sum::<f64>() / total.max(1e-30);
            let placed_bins: Vec<usize> =
                pos.iter().copied().filter(|&b| rm[b].is_finite()).collect();
            let moment: f64 = placed_bins.iter().map(|&b| rm[b]).sum();
            let placed_force: f64 = placed_bins.iter().map(|&b| rz[b]).sum();
            let placed = placed_force >= 0.5 * total;
            out.push(Event {
                class: Verdict::Contact,
                x_mm: s.build_start_mm + centre * s.bin_mm,
                y: placed.then(|| (moment / placed_force.max(1e-30)).clamp(-1.0, 1.0)),
                length_mm: w as f64 * s.bin_mm,
                peak_fx_n: bins
                    .clone()
                    .map(|b| rx[b])
                    .filter(|v| v.is_finite())
                    .fold(0.0, f64::max),
                peak_fz_n: peak_fz,
                impulse_n_s: pos.iter().map(|&b| rz[b] * f.dwell_s[b]).sum(),
                sigma: score,
                layers_seen: 1,
            });
        }
        out.sort_by(|a, b| a.x_mm.total_cmp(&b.x_mm));
        out
    }

    /// Hopping: the strongest line of the normal force's spectrum over the
    /// covered build platform, against the median power around it.
    fn hopping(
        &self,
        f: &LayerFeatures,
        base: &Baseline,
        scale: f64,
        covered_end: usize,
    ) -> Option<Hop> {
        let s = &self.settings;
        let series: Vec<f64> = f
            .rows
            .iter()
            .map(|&(_, b, fz)| {
                if b >= covered_end {
                    0.0
                } else {
                    fz - scale * base.fz[b]
                }
            })
            .collect();
        let m = series.len();
        if m < 64 {
            return None;
        }
        let mu = series.iter().sum::<f64>() / m as f64;
        let window: Vec<f64> = (0..m)
            .map(|i| 0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / (m - 1) as f64).cos())
            .collect();
        let mut buf: Vec<Complex<f64>> = series
            .iter()
            .zip(&window)
            .map(|(v, w)| Complex::new((v - mu) * w, 0.0))
            .collect();
        FftPlanner::new().plan_fft_forward(m).process(&mut buf);
        let df = 1.0 / (m as f64 * f.dt_s);
        let lo = ((s.hop_min_hz / df).ceil() as usize).max(1);
        let hi = ((s.hop_max_hz / df).floor() as usize).min(m / 2 - 1);
        if hi <= lo + 8 {
            return None;
        }
        let power: Vec<f64> = buf.iter().map(|c| c.norm_sqr()).collect();
        let half = ((hi - lo) / 8).max(8);
        let mut best: Option<Hop> = None;
        for k in lo..=hi {
            let a = k.saturating_sub(half).max(1);
            let b = (k + half).min(m / 2);
            let mut around: Vec<f64> = (a..=b)
                .filter(|j| j.abs_diff(k) > 2)
                .map(|j| power[j])
                .collect();
            let med = median(&mut around);
            let ratio = power[k] / med.max(1e-300);
            if ratio < s.hop_power_ratio {
                continue;
            }
            // A Hann window's coherent gain is 1/2: amplitude 4|X|/m.
            let amp = 4.0 * power[k].sqrt() / m as f64;
            if best.is_none_or(|h| ratio > h.power_ratio)
                && power[k] >= power[k - 1]
                && power[k] >= power[k + 1]
            {
                best = Some(Hop {
                    frequency_hz: k as f64 * df,
                    amplitude_n: amp,
                    power_ratio: ratio,
                });
            }
        }
        let noise = {
            let mut v = base.sd_fz.clone();
            median(&mut v)
        };
        best.filter(|h| h.amplitude_n >= s.hop_min_sigma * noise)
    }

    /// The normal force's excess per bin with the hopping line taken out:
    /// a sinusoid at its frequency fitted to the rows by least squares.
    fn without_line(
        &self,
        f: &LayerFeatures,
        base: &Baseline,
        scale: f64,
        covered_end: usize,
        h: Hop,
    ) -> Vec<f64> {
        let resid = |&(_, b, fz): &(f64, usize, f64)| fz - scale * base.fz[b];
        let fit = |w: f64| {
            let (mut ss, mut cc, mut sc, mut ys, mut yc) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for r in f.rows.iter().filter(|r| r.1 < covered_end) {
                let (sn, cs) = (w * r.0).sin_cos();
                let y = resid(r);
                ss += sn * sn;
                cc += cs * cs;
                sc += sn * cs;
                ys += y * sn;
                yc += y * cs;
            }
            let det = ss * cc - sc * sc;
            if det.abs() > 1e-12 {
                ((ys * cc - yc * sc) / det, (yc * ss - ys * sc) / det)
            } else {
                (0.0, 0.0)
            }
        };
        // The spectrum's bin is 1/T wide: refine the frequency to the one
        // whose sinusoid fits best.
        let df = 1.0 / (f.rows.len().max(1) as f64 * f.dt_s);
        let mut best = (0.0, (0.0, 0.0), 2.0 * std::f64::consts::PI * h.frequency_hz);
        for step in -20..=20 {
            let w = 2.0 * std::f64::consts::PI * (h.frequency_hz + f64::from(step) * df / 20.0);
            let (a, b) = fit(w);
            if a * a + b * b > best.0 {
                best = (a * a + b * b, (a, b), w);
            }
        }
        let ((a, b), w) = (best.1, best.2);
        let n = base.fz.len();
        let mut sum = vec![(0.0, 0.0); n];
        for r in f.rows.iter().filter(|r| r.1 < covered_end) {
            let (sn, cs) = (w * r.0).sin_cos();
            let e = &mut sum[r.1];
            e.0 += resid(r) - a * sn - b * cs;
            e.1 += 1.0;
        }
        sum.iter()
            .enumerate()
            .map(|(i, (v, c))| {
                if i < covered_end && *c > 0.0 {
                    v / c
                } else {
                    f64::NAN
                }
            })
            .collect()
    }

    /// Follows contacts from layer to layer: a contact at the place of one
    /// in the layer before, stronger, is growing; one of the layer before
    /// that did not come back was debris (its report is returned revised).
    fn track(&mut self, layer: u32, events: &mut [Event], margin_n: f64) -> Option<LayerReport> {
        let s = Arc::clone(&self.settings);
        let same = |a: &Site, e: &Event| {
            (a.x_mm - e.x_mm).abs() <= s.same_place_mm
                && match (a.y, e.y) {
                    (Some(p), Some(q)) => (p - q).abs() <= 2.0 * s.same_place_blade,
                    _ => true,
                }
        };
        let mut matched_prev = vec![false; self.sites.len()];
        let mut new_sites = Vec::new();
        for e in events.iter_mut() {
            let prev = self
                .sites
                .iter()
                .enumerate()
                .find(|(_, site)| site.last_layer + 1 == layer && same(site, e));
            match prev {
                Some((k, site)) => {
                    matched_prev[k] = true;
                    e.layers_seen = site.seen + 1;
                    if e.peak_fz_n > site.peak_fz_n * 1.05 + margin_n {
                        e.class = Verdict::GrowingContact;
                    }
                }
                None => e.layers_seen = 1,
            }
            new_sites.push(Site {
                x_mm: e.x_mm,
                y: e.y,
                last_layer: layer,
                peak_fz_n: e.peak_fz_n,
                seen: e.layers_seen,
            });
        }
        // Contacts of the layer before, seen there for the first time, that
        // did not come back: debris.
        let mut revised = None;
        if let Some(mut last) = self.last.take().filter(|r| r.layer + 1 == layer) {
            let mut changed = false;
            // The sites of the layer before were made from its events, in
            // the same order.
            for (k, ev) in last.events.iter_mut().enumerate() {
                let came_back = matched_prev.get(k).copied().unwrap_or(true);
                if ev.class == Verdict::Contact && ev.layers_seen == 1 && !came_back {
                    ev.class = Verdict::Debris;
                    changed = true;
                }
            }
            if changed {
                let drift = last.classes.contains(&Verdict::DragDrift);
                last.classify(drift);
                revised = Some(last);
            }
        }
        self.sites = new_sites;
        revised
    }
}
