//! Bed measures: packing fraction in volumes (thesis 5.6), its spread,
//! the surface height map and its roughness, and the angle of a heap.

use std::f64::consts::PI;

/// 12-point Gauss–Legendre nodes and weights on [−1, 1].
const GL: [(f64, f64); 6] = [
    (0.125_233_408_511_469, 0.249_147_045_813_403),
    (0.367_831_498_998_180, 0.233_492_536_538_355),
    (0.587_317_954_286_617, 0.203_167_426_723_066),
    (0.769_902_674_194_305, 0.160_078_328_543_346),
    (0.904_117_256_370_475, 0.106_939_325_995_318),
    (0.981_560_634_246_719, 0.047_175_336_386_512),
];

/// Area of a disk of radius `rho` left of the chord at `u` from its centre.
fn disk_left_of(rho: f64, u: f64) -> f64 {
    if u <= -rho {
        0.0
    } else if u >= rho {
        PI * rho * rho
    } else {
        rho * rho * (PI - (u / rho).acos()) + u * (rho * rho - u * u).sqrt()
    }
}

/// Volume of a sphere (centre `x`, `z`, radius `r`) inside the slab
/// x ∈ [x0, x1], z ∈ [z0, z1] (all of y), m³. Exact in z where the strip
/// holds the whole cross-section; otherwise 12-point Gauss–Legendre in z.
///
/// ```
/// let v = dem::metrics::sphere_volume_in_box(0.0, 0.0, 1.0, -2.0, 2.0, -2.0, 0.0);
/// assert!((v - 2.0 / 3.0 * std::f64::consts::PI).abs() < 1e-12);
/// ```
pub fn sphere_volume_in_box(x: f64, z: f64, r: f64, x0: f64, x1: f64, z0: f64, z1: f64) -> f64 {
    let (a, b) = ((z0 - z).max(-r), (z1 - z).min(r));
    if a >= b || x + r <= x0 || x - r >= x1 {
        return 0.0;
    }
    if x - r >= x0 && x + r <= x1 {
        // Whole cross-sections: ∫ π (r² − s²) ds.
        return PI * (r * r * (b - a) - (b * b * b - a * a * a) / 3.0);
    }
    let (mid, half) = (0.5 * (a + b), 0.5 * (b - a));
    let mut v = 0.0;
    for (t, w) in GL {
        for s in [mid - half * t, mid + half * t] {
            let rho = (r * r - s * s).max(0.0).sqrt();
            v += w * (disk_left_of(rho, x1 - x) - disk_left_of(rho, x0 - x));
        }
    }
    v * half
}

/// Packing fraction in bins along x of a layer z ∈ [z0, z1] over the
/// periodic width `width_m`, between x0 and x0 + bins · bin_m.
#[allow(
    clippy::too_many_arguments,
    reason = "the particle arrays and the grid, all plain numbers"
)]
pub fn packing_bins(
    pos: &[[f64; 3]],
    radius: &[f64],
    active: &[bool],
    x0: f64,
    bin_m: f64,
    bins: usize,
    z0: f64,
    z1: f64,
    width_m: f64,
) -> Vec<f64> {
    let mut vol = vec![0.0; bins];
    for i in 0..pos.len() {
        if !active[i] {
            continue;
        }
        let (p, r) = (pos[i], radius[i]);
        let first = (((p[0] - r - x0) / bin_m).floor().max(0.0)) as usize;
        let last = (((p[0] + r - x0) / bin_m).floor()) as isize;
        if last < 0 {
            continue;
        }
        for (b, v) in vol
            .iter_mut()
            .enumerate()
            .take((last as usize + 1).min(bins))
            .skip(first)
        {
            let xa = x0 + b as f64 * bin_m;
            *v += sphere_volume_in_box(p[0], p[2], r, xa, xa + bin_m, z0, z1);
        }
    }
    let cell = bin_m * width_m * (z1 - z0);
    vol.into_iter().map(|v| v / cell).collect()
}

/// Mean and (population) standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n;
    (m, var.sqrt())
}

/// Surface height map over x ∈ [x0, x1] and the periodic width: at each
/// grid node the top of the highest sphere above it, or `floor_z` where
/// none is. Row-major in x, `ny` nodes across y.
#[allow(
    clippy::too_many_arguments,
    reason = "the particle arrays and the grid, all plain numbers"
)]
pub fn height_map(
    pos: &[[f64; 3]],
    radius: &[f64],
    active: &[bool],
    x0: f64,
    x1: f64,
    width_m: f64,
    spacing_m: f64,
    floor_z: f64,
) -> (Vec<f64>, usize) {
    let nx = (((x1 - x0) / spacing_m).round() as usize).max(1);
    let ny = ((width_m / spacing_m).round() as usize).max(1);
    let (hx, hy) = ((x1 - x0) / nx as f64, width_m / ny as f64);
    let mut h = vec![floor_z; nx * ny];
    for i in 0..pos.len() {
        if !active[i] {
            continue;
        }
        let (p, r) = (pos[i], radius[i]);
        if p[0] + r < x0 || p[0] - r > x1 {
            continue;
        }
        let ia = ((p[0] - r - x0) / hx - 0.5).ceil().max(0.0) as usize;
        let ib = (((p[0] + r - x0) / hx - 0.5).floor() as isize).min(nx as isize - 1);
        let ja = ((p[1] - r) / hy - 0.5).ceil() as isize;
        let jb = ((p[1] + r) / hy - 0.5).floor() as isize;
        if ib < ia as isize {
            continue;
        }
        for ix in ia..=(ib as usize) {
            let dx = x0 + (ix as f64 + 0.5) * hx - p[0];
            for jy in ja..=jb {
                let dy = (jy as f64 + 0.5) * hy - p[1];
                let q = r * r - dx * dx - dy * dy;
                if q > 0.0 {
                    let top = p[2] + q.sqrt();
                    let k = ix * ny + jy.rem_euclid(ny as isize) as usize;
                    if top > h[k] {
                        h[k] = top;
                    }
                }
            }
        }
    }
    (h, ny)
}

/// Fixed-base angle of a heap on a platform, degrees: the heap's height
/// over half the platform length, tan α = 2 H / D, as for a cone on a
/// fixed base whose powder runs off the edges. `profile` holds (x, height)
/// pairs sorted by x, heights above the platform; the height is the
/// highest point of the profile averaged over a window of `smooth_m`
/// either side, so that one particle perched on the top does not set it.
/// It uses the whole heap rather than the slope of its flanks, and
/// scatters less between realisations of a small heap; on a small
/// platform its value includes the layer of powder left on the whole
/// platform, so it lies above the flank angle of a flat heap.
pub fn fixed_base_angle_deg(profile: &[(f64, f64)], base_m: f64, smooth_m: f64) -> f64 {
    if profile.is_empty() || base_m.is_nan() || base_m <= 0.0 {
        return f64::NAN;
    }
    let mut peak = f64::NEG_INFINITY;
    let mut lo = 0;
    let mut hi = 0;
    let mut sum = 0.0;
    for &(x, _) in profile {
        while hi < profile.len() && profile[hi].0 <= x + smooth_m {
            sum += profile[hi].1;
            hi += 1;
        }
        while profile[lo].0 < x - smooth_m {
            sum -= profile[lo].1;
            lo += 1;
        }
        peak = peak.max(sum / (hi - lo) as f64);
    }
    (2.0 * peak.max(0.0) / base_m).atan().to_degrees()
}

/// The part of a side view `edge_m` inside the platform edges, and the
/// index of its highest point (None when nothing is inside).
fn inside_and_peak(
    profile: &[(f64, f64)],
    x_min: f64,
    x_max: f64,
    edge_m: f64,
) -> Option<(Vec<(f64, f64)>, usize)> {
    let inside: Vec<(f64, f64)> = profile
        .iter()
        .copied()
        .filter(|(x, _)| *x >= x_min + edge_m && *x <= x_max - edge_m)
        .collect();
    let peak = (0..inside.len()).max_by(|&a, &b| inside[a].1.total_cmp(&inside[b].1))?;
    Some((inside, peak))
}

/// Angle from the horizontal of the least-squares line through `pts`,
/// degrees (NaN for fewer than two points).
fn line_angle_deg(pts: &[(f64, f64)]) -> f64 {
    if pts.len() < 2 {
        return f64::NAN;
    }
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    (sxy / sxx).abs().atan().to_degrees()
}

/// (mean, left, right) of two flanks' angles: the mean of those that are
/// finite.
fn both_flanks(left: f64, right: f64) -> (f64, f64, f64) {
    let mean = match (left.is_finite(), right.is_finite()) {
        (true, true) => 0.5 * (left + right),
        (true, false) => left,
        (false, true) => right,
        (false, false) => f64::NAN,
    };
    (mean, left, right)
}

/// Angle of a heap from its surface profile, degrees: a least-squares
/// line through each flank, from `edge_m` inside the platform edges up to
/// 85 % of the peak height, averaged over both flanks. `profile` holds
/// (x, height) pairs sorted by x. Returns (mean, left, right). A flank too
/// short to fit (a cohesive heap whose peak stays at a platform edge) is
/// NaN, and the mean is then the other flank's.
pub fn heap_angle_deg(
    profile: &[(f64, f64)],
    x_min: f64,
    x_max: f64,
    edge_m: f64,
) -> (f64, f64, f64) {
    let Some((inside, ipk)) =
        inside_and_peak(profile, x_min, x_max, edge_m).filter(|(inside, _)| inside.len() >= 4)
    else {
        return (f64::NAN, f64::NAN, f64::NAN);
    };
    let hpk = inside[ipk].1;
    let fit = |pts: &[(f64, f64)]| {
        let low: Vec<(f64, f64)> = pts.iter().copied().filter(|p| p.1 <= 0.85 * hpk).collect();
        line_angle_deg(&low)
    };
    both_flanks(fit(&inside[..=ipk]), fit(&inside[ipk..]))
}

/// One flank's steepest run of a heap's side view (see
/// [`steepest_flanks`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SteepestRun {
    /// Slope of its least-squares line from the horizontal, degrees.
    pub angle_deg: f64,
    /// Where it sits: the mean x of its points, m.
    pub x_m: f64,
}

/// The steepest run of each flank of a heap's side view, as the thesis
/// measured its heaps (5.5.2: the angle from the platform to the steepest
/// slope of each side): a least-squares line through every run of the
/// flank `window_m` wide (at least four profile points, spanning at least
/// half the window), the steepest kept. The flanks are split at the peak
/// and start `edge_m` inside the platform edges; the window keeps single
/// particles from reading as slopes. Returns (left, right); a flank with
/// no such run is `None`.
pub fn steepest_flanks(
    profile: &[(f64, f64)],
    x_min: f64,
    x_max: f64,
    edge_m: f64,
    window_m: f64,
) -> [Option<SteepestRun>; 2] {
    let Some((inside, ipk)) = inside_and_peak(profile, x_min, x_max, edge_m) else {
        return [None, None];
    };
    let steepest = |pts: &[(f64, f64)]| -> Option<SteepestRun> {
        let mut best: Option<SteepestRun> = None;
        let mut hi = 0;
        for lo in 0..pts.len() {
            while hi < pts.len() && pts[hi].0 - pts[lo].0 <= window_m {
                hi += 1;
            }
            let w = &pts[lo..hi];
            if w.len() < 4 || w[w.len() - 1].0 - w[0].0 < 0.5 * window_m {
                continue;
            }
            let a = line_angle_deg(w);
            if a.is_finite() && best.is_none_or(|b| a > b.angle_deg) {
                let x_m = w.iter().map(|p| p.0).sum::<f64>() / w.len() as f64;
                best = Some(SteepestRun { angle_deg: a, x_m });
            }
        }
        best
    };
    [steepest(&inside[..=ipk]), steepest(&inside[ipk..])]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A heap whose flanks are 40° at the foot and 20° near the top (a
    /// rounded top, as a funnel's outlet leaves it): the steepest slope
    /// reads 40° on both sides, where one line through the whole flank
    /// reads in between; a saw-tooth of single particles on it does not
    /// count as a slope when the window spans several teeth.
    #[test]
    fn the_steepest_slope_is_the_foot_of_a_rounded_heap() {
        let (t40, t20) = (40f64.to_radians().tan(), 20f64.to_radians().tan());
        // Half-width 1 mm: 40° for the outer 0.5 mm, 20° for the inner.
        let h = |x: f64| {
            let d = 1e-3 - x.abs();
            if d <= 0.5e-3 {
                d * t40
            } else {
                0.5e-3 * t40 + (d - 0.5e-3) * t20
            }
        };
        let tooth = 10e-6;
        let profile: Vec<(f64, f64)> = (0..=400)
            .map(|i| -1e-3 + 2e-3 * i as f64 / 400.0)
            .map(|x: f64| {
                let bump = if (x / tooth).round() as i64 % 2 == 0 {
                    2e-6
                } else {
                    0.0
                };
                (x, h(x) + bump)
            })
            .collect();
        // Both flanks read 40°, and sit on the 40° foot (|x| 0.5–1 mm),
        // not at the top.
        for run in steepest_flanks(&profile, -1e-3, 1e-3, 20e-6, 200e-6) {
            let run = run.expect("both flanks have a window");
            assert!((run.angle_deg - 40.0).abs() < 1.0, "{}", run.angle_deg);
            let x = run.x_m.abs();
            assert!(x > 0.55e-3 && x < 0.95e-3, "{x}");
        }
        let (fit, _, _) = heap_angle_deg(&profile, -1e-3, 1e-3, 20e-6);
        assert!(fit > 22.0 && fit < 38.0, "{fit}");
        // With a window narrower than a tooth the teeth read as slopes.
        let narrow = steepest_flanks(&profile, -1e-3, 1e-3, 20e-6, 16e-6)
            .map(|r| r.expect("both flanks have a window").angle_deg)
            .iter()
            .sum::<f64>()
            / 2.0;
        assert!(narrow > 43.0, "{narrow}");
    }

    #[test]
    fn sphere_in_box_matches_quadrants_and_whole() {
        let r = 1.0;
        let full = 4.0 / 3.0 * PI;
        let q = sphere_volume_in_box(0.0, 0.0, r, 0.0, 5.0, 0.0, 5.0);
        assert!((q - full / 4.0).abs() < 1e-3 * full, "{q}");
        let w = sphere_volume_in_box(0.3, 0.1, r, -5.0, 5.0, -5.0, 5.0);
        assert!((w - full).abs() < 1e-12);
        // Bins add up to the whole sphere.
        let parts: f64 = (0..8)
            .map(|k| {
                let a = -2.0 + 0.5 * k as f64;
                sphere_volume_in_box(0.17, 0.0, r, a, a + 0.5, -0.4, 5.0)
            })
            .sum();
        let slab = sphere_volume_in_box(0.17, 0.0, r, -5.0, 5.0, -0.4, 5.0);
        assert!((parts - slab).abs() < 2e-3 * slab, "{parts} {slab}");
    }

    #[test]
    fn heap_angle_of_a_triangle() {
        let prof: Vec<(f64, f64)> = (0..101)
            .map(|k| {
                let x = -1.0 + 0.02 * k as f64;
                (x, (1.0 - x.abs()) * 40f64.to_radians().tan())
            })
            .collect();
        let (m, l, r) = heap_angle_deg(&prof, -1.0, 1.0, 0.05);
        assert!((m - 40.0).abs() < 0.5 && (l - r).abs() < 0.5, "{m} {l} {r}");
    }

    #[test]
    fn fixed_base_angle_of_a_cone_and_a_perched_particle() {
        // A triangle over the whole base at 40°: tan α = 2H/D exactly
        // with no smoothing, and within 1° with a window of 2 % of the
        // base either side (the peak is flattened by the average).
        let prof: Vec<(f64, f64)> = (0..101)
            .map(|k| {
                let x = -1.0 + 0.02 * k as f64;
                (x, (1.0 - x.abs()) * 40f64.to_radians().tan())
            })
            .collect();
        assert!((fixed_base_angle_deg(&prof, 2.0, 0.0) - 40.0).abs() < 1e-9);
        assert!((fixed_base_angle_deg(&prof, 2.0, 0.04) - 40.0).abs() < 1.0);
        // One spike of twice the heap's height on one bin moves the
        // smoothed angle by less than 3°, the raw one to 59°.
        let mut spiky = prof.clone();
        spiky[20].1 = 2.0 * 40f64.to_radians().tan();
        assert!((fixed_base_angle_deg(&spiky, 2.0, 0.0) - 59.2).abs() < 0.1);
        let s = fixed_base_angle_deg(&spiky, 2.0, 0.1);
        assert!((s - 40.0).abs() < 3.0, "{s}");
        assert!(fixed_base_angle_deg(&[], 2.0, 0.1).is_nan());
    }

    #[test]
    fn heap_against_an_edge_is_measured_on_its_one_flank() {
        // A ramp rising at 50° to its peak at the right edge: no right
        // flank, the angle is the left one's (analytic 50°, ±0.5°).
        let prof: Vec<(f64, f64)> = (0..101)
            .map(|k| {
                let x = -1.0 + 0.02 * k as f64;
                (x, (x + 1.0) * 50f64.to_radians().tan())
            })
            .collect();
        let (m, l, r) = heap_angle_deg(&prof, -1.0, 1.0, 0.05);
        assert!(
            r.is_nan() && (m - 50.0).abs() < 0.5 && m == l,
            "{m} {l} {r}"
        );
    }
}
