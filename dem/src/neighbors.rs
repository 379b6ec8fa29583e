//! Neighbour search: a cell grid builds a Verlet list of candidate pairs
//! with a skin, kept until some particle has moved more than half the skin.
//!
//! # Contract
//! After [`NeighborList::build`], for every pair i < j of active particles
//! whose surfaces are closer than `range` (the interaction range beyond
//! touching: the adhesion cut-off), now **or at any later time before
//! [`NeighborList::needs_rebuild`] returns true**, `j` is in row `i`. The
//! list may also hold pairs that are farther apart (up to `range + skin`,
//! and some beyond): callers must check the distance. It never misses one.
//! Rows are sorted by `j`, which lets contact histories move to a rebuilt
//! list by merging rows.

use rayon::prelude::*;

/// The simulation box: bounds and which axes wrap around.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Domain {
    /// Lower corner, m.
    pub lo: [f64; 3],
    /// Upper corner, m. Non-periodic axes: particles beyond the bounds are
    /// still handled (binned into the edge cells), only less efficiently.
    pub hi: [f64; 3],
    /// Whether each axis is periodic with period `hi − lo`.
    pub periodic: [bool; 3],
}

/// A domain's periods in the form the pair loop wants them: a
/// non-periodic axis has an infinite half-period, so that
/// [`Images::delta`] treats every axis alike, without a branch on which
/// are periodic.
#[derive(Debug, Clone, Copy)]
pub struct Images {
    period: [f64; 3],
    /// Half the period on periodic axes, infinity on the others.
    half: [f64; 3],
}

impl Images {
    /// The minimum-image separation a − b: on a periodic axis the
    /// separation is moved by one period when it exceeds half of one.
    #[inline(always)]
    pub fn delta(&self, a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|k| {
            let d = a[k] - b[k];
            let (l, h) = (self.period[k], self.half[k]);
            if d > h {
                d - l
            } else if d < -h {
                d + l
            } else {
                d
            }
        })
    }
}

impl Domain {
    /// The minimum-image separation a − b.
    #[inline]
    pub fn delta(&self, a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        self.images().delta(a, b)
    }

    /// The periods, for [`Images::delta`].
    pub fn images(&self) -> Images {
        let period: [f64; 3] = std::array::from_fn(|k| self.hi[k] - self.lo[k]);
        Images {
            half: std::array::from_fn(|k| {
                if self.periodic[k] {
                    0.5 * period[k]
                } else {
                    f64::INFINITY
                }
            }),
            period,
        }
    }

    /// Wraps a position into the box along the periodic axes.
    #[inline]
    pub fn wrap(&self, p: &mut [f64; 3]) {
        for (k, pk) in p.iter_mut().enumerate() {
            if self.periodic[k] {
                let l = self.hi[k] - self.lo[k];
                if *pk >= self.hi[k] {
                    *pk -= l;
                } else if *pk < self.lo[k] {
                    *pk += l;
                }
            }
        }
    }
}

/// Rows built per task.
const BUILD_CHUNK: usize = 2048;

/// A Verlet list in compressed rows (half list: j > i).
#[derive(Debug, Clone, Default)]
pub struct NeighborList {
    skin_m: f64,
    /// Row starts: row i is `neighbors[offsets[i]..offsets[i + 1]]`.
    pub(crate) offsets: Vec<u32>,
    /// Partner indices, sorted within each row.
    pub(crate) neighbors: Vec<u32>,
    ref_pos: Vec<[f64; 3]>,
    cell_start: Vec<u32>,
    cell_items: Vec<u32>,
    cell_of: Vec<u32>,
    chunk_rows: Vec<(Vec<u32>, Vec<u32>)>,
    builds: u64,
}

struct Grid {
    n: [usize; 3],
    lo: [f64; 3],
    inv: [f64; 3],
}

impl Grid {
    #[inline]
    fn coord(&self, p: [f64; 3]) -> [usize; 3] {
        let mut c = [0usize; 3];
        for k in 0..3 {
            let f = ((p[k] - self.lo[k]) * self.inv[k]).floor();
            c[k] = if f < 0.0 {
                0
            } else {
                (f as usize).min(self.n[k] - 1)
            };
        }
        c
    }
    #[inline]
    fn index(&self, c: [usize; 3]) -> usize {
        (c[0] * self.n[2] + c[2]) * self.n[1] + c[1]
    }
}

impl NeighborList {
    /// An empty list with the given skin, m.
    pub fn new(skin_m: f64) -> Self {
        Self {
            skin_m,
            ..Self::default()
        }
    }

    /// The skin, m.
    pub fn skin_m(&self) -> f64 {
        self.skin_m
    }

    /// How many times the list was built.
    pub fn builds(&self) -> u64 {
        self.builds
    }

    /// Heap memory held by the list and its build buffers, bytes.
    pub fn memory_bytes(&self) -> usize {
        fn cap<T>(v: &Vec<T>) -> usize {
            v.capacity() * std::mem::size_of::<T>()
        }
        cap(&self.offsets)
            + cap(&self.neighbors)
            + cap(&self.ref_pos)
            + cap(&self.cell_start)
            + cap(&self.cell_items)
            + cap(&self.cell_of)
            + cap(&self.chunk_rows)
            + self
                .chunk_rows
                .iter()
                .map(|(a, b)| cap(a) + cap(b))
                .sum::<usize>()
    }

    /// Number of listed pairs.
    pub fn len(&self) -> usize {
        self.neighbors.len()
    }

    /// Whether no pair is listed.
    pub fn is_empty(&self) -> bool {
        self.neighbors.is_empty()
    }

    /// Partners j > i of particle i.
    pub fn row(&self, i: usize) -> &[u32] {
        if i + 1 >= self.offsets.len() {
            return &[];
        }
        &self.neighbors[self.offsets[i] as usize..self.offsets[i + 1] as usize]
    }

    /// All listed pairs (i, j), i < j.
    pub fn pairs(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.offsets.len().saturating_sub(1))
            .flat_map(move |i| self.row(i).iter().map(move |&j| (i, j as usize)))
    }

    /// Whether some particle moved more than half the skin since the last
    /// build (or the particle count changed), so the contract no longer
    /// holds.
    pub fn needs_rebuild(&self, domain: &Domain, pos: &[[f64; 3]]) -> bool {
        if self.ref_pos.len() != pos.len() {
            return true;
        }
        let lim = 0.25 * self.skin_m * self.skin_m;
        pos.iter().zip(&self.ref_pos).any(|(p, r)| {
            let d = domain.delta(*p, *r);
            d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > lim
        })
    }

    /// The positions of the last build, by particle (shorter than the
    /// particle arrays when particles were added since).
    #[inline]
    pub(crate) fn reference_positions(&self) -> &[[f64; 3]] {
        &self.ref_pos
    }

    /// The cell grid for a build and the active particles binned into it
    /// (counting sort: `cell_items` holds them cell by cell, each cell in
    /// increasing index).
    fn bin(
        &mut self,
        domain: &Domain,
        pos: &[[f64; 3]],
        radius: &[f64],
        active: &[bool],
        range_m: f64,
    ) -> Grid {
        let n = pos.len();
        let r_max = radius
            .iter()
            .zip(active)
            .filter(|(_, a)| **a)
            .map(|(r, _)| *r)
            .fold(0.0f64, f64::max);
        let cutoff = 2.0 * r_max + range_m + self.skin_m;
        let mut g = Grid {
            n: [1; 3],
            lo: domain.lo,
            inv: [0.0; 3],
        };
        for k in 0..3 {
            let l = domain.hi[k] - domain.lo[k];
            let cells = if cutoff > 0.0 {
                (l / cutoff).floor() as usize
            } else {
                1
            };
            g.n[k] = cells.clamp(1, 1 << 10);
            g.inv[k] = g.n[k] as f64 / l;
        }
        let ncell = g.n[0] * g.n[1] * g.n[2];
        self.cell_of.clear();
        self.cell_of.resize(n, u32::MAX);
        self.cell_start.clear();
        self.cell_start.resize(ncell + 1, 0);
        for i in 0..n {
            if active[i] {
                let c = g.index(g.coord(pos[i]));
                self.cell_of[i] = c as u32;
                self.cell_start[c + 1] += 1;
            }
        }
        for c in 0..ncell {
            self.cell_start[c + 1] += self.cell_start[c];
        }
        self.cell_items.clear();
        self.cell_items.resize(self.cell_start[ncell] as usize, 0);
        let mut fill: Vec<u32> = self.cell_start[..ncell].to_vec();
        for i in 0..n {
            let c = self.cell_of[i];
            if c != u32::MAX {
                self.cell_items[fill[c as usize] as usize] = i as u32;
                fill[c as usize] += 1;
            }
        }
        g
    }

    /// The active particles in the order of the cells a build would put
    /// them in (the grid's x slabs, then z, then y; within a cell by
    /// index). Numbering particles in this order puts a particle's
    /// partners at nearby indices.
    pub(crate) fn cell_order(
        &mut self,
        domain: &Domain,
        pos: &[[f64; 3]],
        radius: &[f64],
        active: &[bool],
        range_m: f64,
    ) -> &[u32] {
        self.bin(domain, pos, radius, active, range_m);
        &self.cell_items
    }

    /// Rebuilds the list for particles at `pos` with radii `radius`;
    /// inactive particles get empty rows and appear in no row. `range_m` is
    /// the interaction range beyond touching.
    pub fn build(
        &mut self,
        domain: &Domain,
        pos: &[[f64; 3]],
        radius: &[f64],
        active: &[bool],
        range_m: f64,
    ) {
        let n = pos.len();
        self.builds += 1;
        self.ref_pos.clear();
        self.ref_pos.extend_from_slice(pos);
        let g = self.bin(domain, pos, radius, active, range_m);
        // Offsets of the stencil along each axis, without duplicates when a
        // periodic axis has fewer than three cells.
        let stencil = |k: usize| -> Vec<isize> {
            match (domain.periodic[k], g.n[k]) {
                (true, 1) => vec![0],
                (true, 2) => vec![0, 1],
                _ => vec![-1, 0, 1],
            }
        };
        let st = [stencil(0), stencil(1), stencil(2)];
        let chunks = n.div_ceil(BUILD_CHUNK).max(1);
        if self.chunk_rows.len() < chunks {
            self.chunk_rows.resize_with(chunks, Default::default);
        }
        let (cell_start, cell_items, cell_of) = (&self.cell_start, &self.cell_items, &self.cell_of);
        let skin = self.skin_m;
        self.chunk_rows[..chunks]
            .par_iter_mut()
            .enumerate()
            .for_each(|(c, (nbrs, counts))| {
                nbrs.clear();
                counts.clear();
                let lo = c * BUILD_CHUNK;
                let hi = ((c + 1) * BUILD_CHUNK).min(n);
                for i in lo..hi {
                    let start = nbrs.len();
                    if cell_of[i] != u32::MAX {
                        let ci = g.coord(pos[i]);
                        for &ox in &st[0] {
                            for &oy in &st[1] {
                                for &oz in &st[2] {
                                    let o = [ox, oy, oz];
                                    let mut cc = [0usize; 3];
                                    let mut ok = true;
                                    for k in 0..3 {
                                        let v = ci[k] as isize + o[k];
                                        let m = g.n[k] as isize;
                                        cc[k] = if v < 0 || v >= m {
                                            if domain.periodic[k] {
                                                v.rem_euclid(m) as usize
                                            } else {
                                                ok = false;
                                                0
                                            }
                                        } else {
                                            v as usize
                                        };
                                    }
                                    if !ok {
                                        continue;
                                    }
                                    let cell = g.index(cc);
                                    let items = &cell_items
                                        [cell_start[cell] as usize..cell_start[cell + 1] as usize];
                                    for &j in items {
                                        let j = j as usize;
                                        if j <= i {
                                            continue;
                                        }
                                        let d = domain.delta(pos[i], pos[j]);
                                        let reach = radius[i] + radius[j] + range_m + skin;
                                        if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < reach * reach {
                                            nbrs.push(j as u32);
                                        }
                                    }
                                }
                            }
                        }
                    }
                    nbrs[start..].sort_unstable();
                    counts.push((nbrs.len() - start) as u32);
                }
            });
        self.offsets.clear();
        self.offsets.reserve(n + 1);
        self.offsets.push(0);
        self.neighbors.clear();
        let mut total = 0u32;
        for (nbrs, counts) in &self.chunk_rows[..chunks] {
            for &c in counts {
                total += c;
                self.offsets.push(total);
            }
            self.neighbors.extend_from_slice(nbrs);
        }
        if n == 0 {
            self.offsets.truncate(1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use std::collections::HashSet;

    fn brute(domain: &Domain, pos: &[[f64; 3]], r: &[f64], range: f64) -> HashSet<(usize, usize)> {
        let mut s = HashSet::new();
        for i in 0..pos.len() {
            for j in i + 1..pos.len() {
                let d = domain.delta(pos[i], pos[j]);
                let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                if dist < r[i] + r[j] + range {
                    s.insert((i, j));
                }
            }
        }
        s
    }

    #[test]
    fn never_misses_a_pair_against_brute_force() {
        for seed in 0..12u64 {
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            let periodic = [seed % 3 == 0, seed % 2 == 0, false];
            // Narrow periodic widths exercise the one- and two-cell cases.
            let ly = [0.5, 0.25, 0.12][seed as usize % 3];
            let domain = Domain {
                lo: [0.0, 0.0, 0.0],
                hi: [1.0, ly, 0.6],
                periodic,
            };
            let n = 400;
            let mut pos: Vec<[f64; 3]> = (0..n)
                .map(|_| {
                    [
                        rng.random_range(-0.05..1.05),
                        rng.random_range(0.0..ly),
                        rng.random_range(-0.05..0.65),
                    ]
                })
                .collect();
            let r: Vec<f64> = (0..n).map(|_| rng.random_range(0.01..0.03)).collect();
            let active: Vec<bool> = (0..n).map(|i| i % 17 != 3).collect();
            let (range, skin) = (0.004, 0.01);
            let mut nl = NeighborList::new(skin);
            nl.build(&domain, &pos, &r, &active, range);
            let listed: HashSet<(usize, usize)> = nl.pairs().collect();
            for row in 0..n {
                assert!(nl.row(row).windows(2).all(|w| w[0] < w[1]), "rows sorted");
            }
            // Move every particle by up to just under half the skin.
            for _ in 0..3 {
                for p in pos.iter_mut() {
                    let u: [f64; 3] = [rng.random(), rng.random(), rng.random()];
                    let v = [u[0] - 0.5, u[1] - 0.5, u[2] - 0.5];
                    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
                    let s = 0.499 * skin * rng.random::<f64>() / l;
                    let base = *p;
                    *p = [base[0] + v[0] * s, base[1] + v[1] * s, base[2] + v[2] * s];
                }
                let truth = brute(&domain, &pos, &r, range);
                for (i, j) in truth {
                    if active[i] && active[j] {
                        assert!(listed.contains(&(i, j)), "seed {seed}: missed ({i}, {j})");
                    }
                }
                // Reset to the built positions for the next trial.
                pos.clone_from(&nl.ref_pos);
            }
            assert!(!nl.needs_rebuild(&domain, &pos));
            for (i, j) in listed {
                assert!(active[i] && active[j] && i < j);
            }
        }
    }
}
