//! The particle system and its integrator: compact per-particle arrays,
//! walls, the Verlet list with per-pair spring histories, and the step
//! pipeline (kick–drift, neighbour rebuild, forces, kick) run in parallel
//! over fixed chunks of particles.
//!
//! Chunks depend only on the particle count and every sum is taken in a
//! fixed order, so results are bit-identical for any number of threads.
//!
//! At each neighbour rebuild the particles are renumbered in the order of
//! the neighbour grid's cells, so that a particle's partners sit at nearby
//! indices: the pair loop reads memory close to what it just read, and most
//! pairs fall within one chunk instead of crossing to another (a settled
//! bed in insertion order has nearly every pair crossing). Callers never see
//! the internal numbering: every method takes and returns the index a
//! particle got from [`Simulation::add_particle`].

use std::cell::OnceCell;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::contact::{
    ContactModel, ContactState, Interaction, OverlapRoots, PairConsts, add, cross, dot, scale, sub,
};
use super::geometry::Wall;
use super::neighbors::{Domain, NeighborList};

/// Settings of a [`Simulation`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimConfig {
    /// Box and periodicity.
    pub domain: Domain,
    /// Gravitational acceleration, m/s².
    pub gravity_m_s2: [f64; 3],
    /// Contact model.
    pub contact: ContactModel,
    /// Time step, s.
    pub dt_s: f64,
    /// Verlet skin, m.
    pub skin_m: f64,
    /// Worker threads (0: one per core).
    pub threads: usize,
}

/// Wall-clock time spent in each stage, s.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StageTimes {
    /// Contact forces (pairs and walls).
    pub force_s: f64,
    /// Neighbour-list checks and rebuilds, with history transfer.
    pub neighbor_s: f64,
    /// Integration (both half kicks and the drift).
    pub integrate_s: f64,
}

/// A chunk of a per-particle vector array.
type Vecs<'a> = &'a mut [[f64; 3]];
/// One chunk's share of the drift: index, ((((((position, velocity),
/// angular velocity), predicted velocity), predicted angular velocity),
/// accumulators), largest squared displacement).
type DriftChunk<'a> = (
    usize,
    (
        (
            ((((Vecs<'a>, Vecs<'a>), Vecs<'a>), Vecs<'a>), Vecs<'a>),
            &'a mut [Accum],
        ),
        &'a mut f64,
    ),
);
/// One chunk's share of the force gather: index, ((accumulators,
/// velocity), angular velocity).
type KickChunk<'a> = (usize, ((&'a mut [Accum], Vecs<'a>), Vecs<'a>));

#[derive(Debug, Clone, Copy, Default)]
struct Accum {
    f: [f64; 3],
    t: [f64; 3],
}

/// A pair force on a particle of a later chunk, added there in the second
/// pass.
#[derive(Debug, Clone, Copy)]
struct Spill {
    j: u32,
    f: [f64; 3],
    t: [f64; 3],
}

/// Particles, walls and the pipeline's buffers.
pub struct Simulation {
    cfg: SimConfig,
    pool: rayon::ThreadPool,
    pos: Vec<[f64; 3]>,
    vel: Vec<[f64; 3]>,
    omega: Vec<[f64; 3]>,
    vpred: Vec<[f64; 3]>,
    wpred: Vec<[f64; 3]>,
    acc: Vec<Accum>,
    radius: Vec<f64>,
    mass: Vec<f64>,
    inv_mass: Vec<f64>,
    inv_inertia: Vec<f64>,
    ext_force: Vec<[f64; 3]>,
    fixed: Vec<bool>,
    active: Vec<bool>,
    density: f64,
    walls: Vec<Wall>,
    /// Per particle (compressed rows): the walls it may touch before the
    /// next neighbour rebuild. A wall at rest is left out of a particle's
    /// row while it is farther than the adhesion range plus the skin; a
    /// moving wall is in every row.
    wall_offsets: Vec<u32>,
    wall_cands: Vec<u16>,
    walls_changed: bool,
    wall_hist: Vec<[f64; 6]>,
    wall_force: Vec<[f64; 3]>,
    nlist: NeighborList,
    pair_hist: Vec<[f64; 6]>,
    pair_hist_new: Vec<[f64; 6]>,
    /// Per listed pair: the squared centre distance below which it
    /// interacts, and its constants.
    pair_reach2: Vec<f64>,
    pair_consts: Vec<PairConsts>,
    old_offsets: Vec<u32>,
    old_neighbors: Vec<u32>,
    /// `spills[k][t]`: forces that chunk `k` found on particles of chunk
    /// `t` (> `k`), in the order they were found.
    spills: Vec<Vec<Vec<Spill>>>,
    chunk_wall_force: Vec<Vec<[f64; 3]>>,
    chunk_disp2: Vec<f64>,
    dirty: bool,
    forces_valid: bool,
    /// The last step's forces still lack the spilled pair forces and its
    /// second half kick (only between the steps of one `run`).
    kick_pending: bool,
    time_s: f64,
    steps: u64,
    times: StageTimes,
    /// Internal index → the caller's index.
    ext_of: Vec<u32>,
    /// The caller's index → internal index.
    slot: Vec<u32>,
    /// Whether the internal numbering is still the caller's.
    identity: bool,
    /// Whether rebuilds renumber (see [`Simulation::set_renumbering`]).
    renumbering: bool,
    /// The per-particle arrays in the caller's order, gathered on first use
    /// after a change (only when the numbering differs).
    view: View,
}

/// Per-particle arrays in the caller's numbering, each filled when first
/// asked for and dropped when the internal one changes.
#[derive(Default)]
struct View {
    pos: OnceCell<Vec<[f64; 3]>>,
    vel: OnceCell<Vec<[f64; 3]>>,
    omega: OnceCell<Vec<[f64; 3]>>,
    radius: OnceCell<Vec<f64>>,
    mass: OnceCell<Vec<f64>>,
    active: OnceCell<Vec<bool>>,
}

impl View {
    /// Drops the views of the arrays that move every step.
    fn motion_changed(&mut self) {
        self.pos.take();
        self.vel.take();
        self.omega.take();
    }
    fn all_changed(&mut self) {
        *self = Self::default();
    }
}

/// Walks two rows sorted by partner, `old` (its partner read by `key`) and
/// `new`, and calls `hit(a, b)` for each partner in both, with its position
/// in each.
fn for_shared_partners<T>(
    old: &[T],
    key: impl Fn(&T) -> u32,
    new: &[u32],
    mut hit: impl FnMut(usize, usize),
) {
    let (mut a, mut b) = (0, 0);
    while a < old.len() && b < new.len() {
        let (ja, jb) = (key(&old[a]), new[b]);
        if ja == jb {
            hit(a, b);
            a += 1;
            b += 1;
        } else if ja < jb {
            a += 1;
        } else {
            b += 1;
        }
    }
}

/// `internal` in the caller's numbering: element `e` is `internal[slot[e]]`.
fn gather<T: Copy>(internal: &[T], slot: &[u32]) -> Vec<T> {
    slot.iter().map(|&k| internal[k as usize]).collect()
}

/// Reorders `v` so that element `k` becomes `v[order[k]]`.
fn permute<T: Copy>(v: &mut Vec<T>, order: &[u32], scratch: &mut Vec<T>) {
    scratch.clear();
    scratch.extend(order.iter().map(|&o| v[o as usize]));
    std::mem::swap(v, scratch);
}

/// Below this many particles the chunks run one after the other on the
/// calling thread: waking the pool costs more than it saves.
pub const PARALLEL_MIN_PARTICLES: usize = 3000;

/// Particles per chunk for `n` particles (depends on `n` only).
fn chunk_len(n: usize) -> usize {
    let chunks = (n / 256).clamp(1, 64);
    n.div_ceil(chunks).max(1)
}

/// Adds to chunk `t` (its accumulators `a`, the first at particle `lo`)
/// the forces the earlier chunks found on its particles: chunk by chunk in
/// order, each in the order found, so that the sums do not depend on how
/// the chunks were scheduled.
#[inline]
fn add_spills(spills: &[Vec<Vec<Spill>>], t: usize, lo: usize, a: &mut [Accum]) {
    for from in &spills[..t.min(spills.len())] {
        let Some(mine) = from.get(t) else { continue };
        for s in mine {
            debug_assert!((lo..lo + a.len()).contains(&(s.j as usize)));
            let e = &mut a[s.j as usize - lo];
            e.f = add(e.f, s.f);
            e.t = add(e.t, s.t);
        }
    }
}

/// What a half kick needs of one free particle.
struct Kick {
    ext: [f64; 3],
    inv_mass: f64,
    inv_inertia: f64,
    g: [f64; 3],
    dt: f64,
}

impl Kick {
    /// Linear acceleration under the forces `a`, external force and gravity.
    #[inline(always)]
    fn linear(&self, a: &Accum) -> [f64; 3] {
        add(scale(add(a.f, self.ext), self.inv_mass), self.g)
    }

    /// The second half kick of velocity Verlet with the step's forces `a`.
    #[inline(always)]
    fn second_half(&self, a: &Accum, v: &mut [f64; 3], w: &mut [f64; 3]) {
        let acc_lin = self.linear(a);
        *v = add(*v, scale(acc_lin, 0.5 * self.dt));
        *w = add(*w, scale(a.t, 0.5 * self.dt * self.inv_inertia));
    }
}

impl Simulation {
    /// An empty system of particles of material density `density_kg_m3`.
    ///
    /// # Panics
    /// If the thread pool cannot be created.
    pub fn new(cfg: SimConfig, density_kg_m3: f64) -> Self {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.threads)
            .build()
            .expect("thread pool");
        Self {
            cfg,
            pool,
            pos: Vec::new(),
            vel: Vec::new(),
            omega: Vec::new(),
            vpred: Vec::new(),
            wpred: Vec::new(),
            acc: Vec::new(),
            radius: Vec::new(),
            mass: Vec::new(),
            inv_mass: Vec::new(),
            inv_inertia: Vec::new(),
            ext_force: Vec::new(),
            fixed: Vec::new(),
            active: Vec::new(),
            density: density_kg_m3,
            walls: Vec::new(),
            wall_offsets: Vec::new(),
            wall_cands: Vec::new(),
            walls_changed: true,
            wall_hist: Vec::new(),
            wall_force: Vec::new(),
            nlist: NeighborList::new(cfg.skin_m),
            pair_hist: Vec::new(),
            pair_hist_new: Vec::new(),
            pair_reach2: Vec::new(),
            pair_consts: Vec::new(),
            old_offsets: Vec::new(),
            old_neighbors: Vec::new(),
            spills: Vec::new(),
            chunk_wall_force: Vec::new(),
            chunk_disp2: Vec::new(),
            dirty: true,
            forces_valid: false,
            kick_pending: false,
            time_s: 0.0,
            steps: 0,
            times: StageTimes::default(),
            ext_of: Vec::new(),
            slot: Vec::new(),
            identity: true,
            renumbering: true,
            view: View::default(),
        }
    }

    /// The caller's array `internal` in the caller's numbering.
    fn external<'a, T: Copy>(&'a self, cell: &'a OnceCell<Vec<T>>, internal: &'a [T]) -> &'a [T] {
        if self.identity {
            internal
        } else {
            cell.get_or_init(|| gather(internal, &self.slot))
        }
    }

    /// Internal index of the caller's particle `i`.
    #[inline]
    fn at(&self, i: usize) -> usize {
        self.slot[i] as usize
    }

    /// Whether neighbour rebuilds renumber the particles along the cells
    /// (the default). Off, the internal numbering stays the caller's: the
    /// same physics with other rounding, slower; for comparisons.
    pub fn set_renumbering(&mut self, on: bool) {
        self.renumbering = on;
    }

    /// Whether a stage runs its chunks on the pool: with enough particles
    /// and more than one worker (a one-thread pool would only add a hand-off
    /// to another thread and back per stage). The chunks and the order of
    /// every sum are the same either way.
    fn parallel(&self, n: usize) -> bool {
        n >= PARALLEL_MIN_PARTICLES && self.pool.current_num_threads() > 1
    }

    /// The settings.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Adds a sphere at rest and returns its index.
    pub fn add_particle(&mut self, pos_m: [f64; 3], radius_m: f64) -> usize {
        let m = self.density * 4.0 / 3.0 * std::f64::consts::PI * radius_m.powi(3);
        self.pos.push(pos_m);
        self.vel.push([0.0; 3]);
        self.omega.push([0.0; 3]);
        self.vpred.push([0.0; 3]);
        self.wpred.push([0.0; 3]);
        self.acc.push(Accum::default());
        self.radius.push(radius_m);
        self.mass.push(m);
        self.inv_mass.push(1.0 / m);
        self.inv_inertia.push(1.0 / (0.4 * m * radius_m * radius_m));
        self.ext_force.push([0.0; 3]);
        self.fixed.push(false);
        self.active.push(true);
        let nw = self.walls.len();
        self.wall_hist.extend(std::iter::repeat_n([0.0; 6], nw));
        self.dirty = true;
        self.forces_valid = false;
        let id = self.pos.len() - 1;
        let id32 = u32::try_from(id).expect("fewer than 2³² particles");
        self.ext_of.push(id32);
        self.slot.push(id32);
        self.view.all_changed();
        id
    }

    /// Adds a wall and returns its index.
    ///
    /// # Panics
    /// If the wall's shape is not a solid ([`Wall::is_valid`]): a wall is
    /// built by the scenarios from checked parameters, so this is a bug.
    pub fn add_wall(&mut self, wall: Wall) -> usize {
        assert!(wall.is_valid(), "not a solid wall: {:?}", wall.shape);
        let nw = self.walls.len();
        assert!(nw < usize::from(u16::MAX), "more than 65,535 walls");
        let n = self.pos.len();
        let mut h = Vec::with_capacity(n * (nw + 1));
        for i in 0..n {
            h.extend_from_slice(&self.wall_hist[i * nw..(i + 1) * nw]);
            h.push([0.0; 6]);
        }
        self.wall_hist = h;
        self.walls.push(wall);
        self.wall_force.push([0.0; 3]);
        self.walls_changed = true;
        self.forces_valid = false;
        nw
    }

    /// Wall `w`.
    pub fn wall(&self, w: usize) -> &Wall {
        &self.walls[w]
    }

    /// Wall `w`, to change its velocity or position.
    pub fn wall_mut(&mut self, w: usize) -> &mut Wall {
        self.walls_changed = true;
        &mut self.walls[w]
    }

    /// Force the particles put on wall `w` in the last force evaluation, N.
    pub fn wall_force_n(&self, w: usize) -> [f64; 3] {
        self.wall_force[w]
    }

    /// Sets a particle's velocity, m/s.
    pub fn set_velocity(&mut self, i: usize, v_m_s: [f64; 3]) {
        let k = self.at(i);
        self.vel[k] = v_m_s;
        self.view.vel.take();
    }

    /// Sets a particle's angular velocity, rad/s.
    pub fn set_angular_velocity(&mut self, i: usize, w_rad_s: [f64; 3]) {
        let k = self.at(i);
        self.omega[k] = w_rad_s;
        self.view.omega.take();
    }

    /// Moves a particle, m.
    pub fn set_position(&mut self, i: usize, pos_m: [f64; 3]) {
        let k = self.at(i);
        self.pos[k] = pos_m;
        self.view.pos.take();
        self.dirty = true;
        self.forces_valid = false;
    }

    /// A fixed particle moves at its set velocity whatever the forces.
    pub fn set_fixed(&mut self, i: usize, fixed: bool) {
        let k = self.at(i);
        self.fixed[k] = fixed;
    }

    /// A constant external force on a particle, N (besides gravity).
    pub fn set_external_force(&mut self, i: usize, f_n: [f64; 3]) {
        let k = self.at(i);
        self.ext_force[k] = f_n;
    }

    /// Takes a particle out of the simulation (it keeps its last state).
    pub fn deactivate(&mut self, i: usize) {
        let k = self.at(i);
        if self.active[k] {
            self.active[k] = false;
            self.acc[k] = Accum::default();
            self.view.active.take();
            self.dirty = true;
        }
    }

    /// Number of particles, active or not.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// Whether there are no particles.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// Positions, m.
    pub fn positions(&self) -> &[[f64; 3]] {
        self.external(&self.view.pos, &self.pos)
    }
    /// Velocities, m/s.
    pub fn velocities(&self) -> &[[f64; 3]] {
        self.external(&self.view.vel, &self.vel)
    }
    /// Angular velocities, rad/s.
    pub fn angular_velocities(&self) -> &[[f64; 3]] {
        self.external(&self.view.omega, &self.omega)
    }
    /// Radii, m.
    pub fn radii(&self) -> &[f64] {
        self.external(&self.view.radius, &self.radius)
    }
    /// Masses, kg.
    pub fn masses(&self) -> &[f64] {
        self.external(&self.view.mass, &self.mass)
    }
    /// Which particles take part.
    pub fn active(&self) -> &[bool] {
        self.external(&self.view.active, &self.active)
    }
    /// Contact force on particle `i` (pairs and walls, no gravity) from
    /// the last force evaluation, N.
    pub fn contact_force_n(&self, i: usize) -> [f64; 3] {
        self.acc[self.at(i)].f
    }
    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }
    /// Time step, s.
    pub fn dt_s(&self) -> f64 {
        self.cfg.dt_s
    }
    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }
    /// Time spent per stage so far.
    pub fn stage_times(&self) -> StageTimes {
        self.times
    }
    /// Neighbour-list builds so far.
    pub fn neighbor_builds(&self) -> u64 {
        self.nlist.builds()
    }
    /// Listed candidate pairs.
    pub fn neighbor_pairs(&self) -> usize {
        self.nlist.len()
    }
    /// Heap memory held by the particles, walls, neighbour list, contact
    /// histories and step buffers, bytes (vector capacities; the thread
    /// pool's stacks are not counted).
    pub fn memory_bytes(&self) -> usize {
        fn cap<T>(v: &Vec<T>) -> usize {
            v.capacity() * std::mem::size_of::<T>()
        }
        let nested = |v: &Vec<Vec<Vec<Spill>>>| -> usize {
            cap(v)
                + v.iter()
                    .map(|w| cap(w) + w.iter().map(cap).sum::<usize>())
                    .sum::<usize>()
        };
        cap(&self.pos)
            + cap(&self.vel)
            + cap(&self.omega)
            + cap(&self.vpred)
            + cap(&self.wpred)
            + cap(&self.acc)
            + cap(&self.radius)
            + cap(&self.mass)
            + cap(&self.inv_mass)
            + cap(&self.inv_inertia)
            + cap(&self.ext_force)
            + cap(&self.fixed)
            + cap(&self.active)
            + cap(&self.walls)
            + cap(&self.wall_offsets)
            + cap(&self.wall_cands)
            + cap(&self.wall_hist)
            + cap(&self.wall_force)
            + self.nlist.memory_bytes()
            + cap(&self.pair_hist)
            + cap(&self.pair_hist_new)
            + cap(&self.pair_reach2)
            + cap(&self.pair_consts)
            + cap(&self.old_offsets)
            + cap(&self.old_neighbors)
            + nested(&self.spills)
            + cap(&self.chunk_wall_force)
            + self.chunk_wall_force.iter().map(cap).sum::<usize>()
            + cap(&self.chunk_disp2)
            + cap(&self.ext_of)
            + cap(&self.slot)
    }
    /// Translational kinetic energy of the active, free particles, J.
    pub fn kinetic_energy_j(&self) -> f64 {
        (0..self.len())
            .filter(|&i| self.active[i] && !self.fixed[i])
            .map(|i| 0.5 * self.mass[i] * dot(self.vel[i], self.vel[i]))
            .sum()
    }
    /// Largest speed of an active, free particle, m/s.
    pub fn max_speed_m_s(&self) -> f64 {
        (0..self.len())
            .filter(|&i| self.active[i] && !self.fixed[i])
            .map(|i| dot(self.vel[i], self.vel[i]))
            .fold(0.0, f64::max)
            .sqrt()
    }

    /// Advances `n` steps.
    pub fn run(&mut self, n: u64) {
        // Within a run each step's second half kick waits for the next
        // step's first, so that the two share one pass over the particles.
        for k in 0..n {
            self.advance(k + 1 < n);
        }
    }

    /// Advances one step of velocity Verlet: half kick and drift with the
    /// old forces, walls move, forces at the new positions (dampers and
    /// springs see the velocity predicted at the end of the step), second
    /// half kick.
    pub fn step(&mut self) {
        self.advance(false);
    }

    /// One step; with `defer` the second half kick is left to the next
    /// call, which must follow at once.
    fn advance(&mut self, defer: bool) {
        if !self.forces_valid {
            self.vpred.clone_from(&self.vel);
            self.wpred.clone_from(&self.omega);
            self.rebuild_if_needed(true);
            self.compute_forces();
            self.finish_forces(false);
            self.forces_valid = true;
        }
        let t0 = Instant::now();
        let finish = std::mem::take(&mut self.kick_pending);
        self.kick_drift(finish);
        let dt = self.cfg.dt_s;
        for w in &mut self.walls {
            w.advance(dt);
        }
        let t1 = Instant::now();
        self.rebuild_if_needed(false);
        let t2 = Instant::now();
        self.compute_forces();
        let t3 = Instant::now();
        if defer {
            self.kick_pending = true;
        } else {
            self.finish_forces(true);
        }
        let t4 = Instant::now();
        self.times.integrate_s += (t1 - t0).as_secs_f64() + (t4 - t3).as_secs_f64();
        self.times.neighbor_s += (t2 - t1).as_secs_f64();
        self.times.force_s += (t3 - t2).as_secs_f64();
        self.time_s += dt;
        self.steps += 1;
        self.view.motion_changed();
    }

    fn rebuild_if_needed(&mut self, force: bool) {
        let lim = 0.25 * self.cfg.skin_m * self.cfg.skin_m;
        let moved = self.chunk_disp2.iter().any(|&d| d > lim);
        if !(force || self.dirty || moved) {
            if self.walls_changed {
                self.build_wall_candidates();
            }
            return;
        }
        let range = self.cfg.contact.adhesion_cutoff_m;
        self.old_offsets.clone_from(&self.nlist.offsets);
        self.old_neighbors.clone_from(&self.nlist.neighbors);
        let renumbered = self.renumber(range);
        self.nlist.build(
            &self.cfg.domain,
            &self.pos,
            &self.radius,
            &self.active,
            range,
        );
        let new_len = self.nlist.neighbors.len();
        self.pair_hist_new.clear();
        self.pair_hist_new.resize(new_len, [0.0; 6]);
        match renumbered {
            None => self.carry_histories_same_numbering(),
            Some(new_of) => self.carry_histories_renumbered(&new_of),
        }
        std::mem::swap(&mut self.pair_hist, &mut self.pair_hist_new);
        self.pair_reach2.clear();
        self.pair_consts.clear();
        let model = &self.cfg.contact;
        for i in 0..self.pos.len() {
            let (ri, mi) = (self.radius[i], self.mass[i]);
            for &j in self.nlist.row(i) {
                let (rj, mj) = (self.radius[j as usize], self.mass[j as usize]);
                let reach = ri + rj + range;
                self.pair_reach2.push(reach * reach);
                self.pair_consts.push(model.pair_consts(
                    ri * rj / (ri + rj),
                    mi * mj / (mi + mj),
                    &model.particle,
                ));
            }
        }
        self.dirty = false;
        self.chunk_disp2.iter_mut().for_each(|d| *d = 0.0);
        self.build_wall_candidates();
    }

    /// Renumbers the particles in the neighbour grid's cell order (inactive
    /// ones last, in their old order) and returns, for each old internal
    /// index, its new one; `None` if the order did not change. Every
    /// per-particle array moves with it.
    fn renumber(&mut self, range: f64) -> Option<Vec<u32>> {
        if !self.renumbering {
            return None;
        }
        let n = self.pos.len();
        let mut order: Vec<u32> = self
            .nlist
            .cell_order(
                &self.cfg.domain,
                &self.pos,
                &self.radius,
                &self.active,
                range,
            )
            .to_vec();
        order.extend((0..n as u32).filter(|&i| !self.active[i as usize]));
        debug_assert_eq!(order.len(), n);
        if order.iter().enumerate().all(|(k, &o)| o as usize == k) {
            return None;
        }
        let mut v3 = Vec::new();
        permute(&mut self.pos, &order, &mut v3);
        permute(&mut self.vel, &order, &mut v3);
        permute(&mut self.omega, &order, &mut v3);
        permute(&mut self.vpred, &order, &mut v3);
        permute(&mut self.wpred, &order, &mut v3);
        permute(&mut self.ext_force, &order, &mut v3);
        let mut v1 = Vec::new();
        permute(&mut self.radius, &order, &mut v1);
        permute(&mut self.mass, &order, &mut v1);
        permute(&mut self.inv_mass, &order, &mut v1);
        permute(&mut self.inv_inertia, &order, &mut v1);
        let mut vb = Vec::new();
        permute(&mut self.fixed, &order, &mut vb);
        permute(&mut self.active, &order, &mut vb);
        permute(&mut self.acc, &order, &mut Vec::new());
        permute(&mut self.ext_of, &order, &mut Vec::new());
        let nw = self.walls.len();
        if nw > 0 {
            let mut wh = Vec::with_capacity(self.wall_hist.len());
            for &o in &order {
                let o = o as usize;
                wh.extend_from_slice(&self.wall_hist[o * nw..(o + 1) * nw]);
            }
            self.wall_hist = wh;
        }
        let mut new_of = vec![0u32; n];
        for (k, &o) in order.iter().enumerate() {
            new_of[o as usize] = k as u32;
        }
        for (k, &e) in self.ext_of.iter().enumerate() {
            self.slot[e as usize] = k as u32;
        }
        self.identity = false;
        self.view.all_changed();
        Some(new_of)
    }

    /// Moves each spring history of the old list to the same pair in the
    /// rebuilt one (rows merge: both sorted by partner).
    fn carry_histories_same_numbering(&mut self) {
        let n_old = self.old_offsets.len().saturating_sub(1);
        for i in 0..self.pos.len().min(n_old) {
            let (a0, a1) = (
                self.old_offsets[i] as usize,
                self.old_offsets[i + 1] as usize,
            );
            let (b0, b1) = (
                self.nlist.offsets[i] as usize,
                self.nlist.offsets[i + 1] as usize,
            );
            let (old, new) = (&self.pair_hist, &mut self.pair_hist_new);
            for_shared_partners(
                &self.old_neighbors[a0..a1],
                |&j| j,
                &self.nlist.neighbors[b0..b1],
                |a, b| new[b0 + b] = old[a0 + a],
            );
        }
    }

    /// The same after a renumbering (`new_of`: old index → new): the old
    /// pairs are filed by their lower new index and merged with the
    /// rebuilt rows. A pair whose two particles swapped order is seen from
    /// the other particle: its tangential displacement changes sign (the
    /// relative velocity and the normal both do), its rolling displacement
    /// does not (R* (ω_i − ω_j) × n is symmetric).
    fn carry_histories_renumbered(&mut self, new_of: &[u32]) {
        let n = self.pos.len();
        let n_old = self.old_offsets.len().saturating_sub(1).min(new_of.len());
        let mut start = vec![0u32; n + 1];
        for a in 0..n_old {
            for k in self.old_offsets[a] as usize..self.old_offsets[a + 1] as usize {
                let (na, nb) = (new_of[a], new_of[self.old_neighbors[k] as usize]);
                start[na.min(nb) as usize + 1] += 1;
            }
        }
        for i in 0..n {
            start[i + 1] += start[i];
        }
        // (partner, old slot, swapped)
        let mut filed = vec![(0u32, 0u32, false); start[n] as usize];
        let mut fill = start[..n].to_vec();
        for a in 0..n_old {
            for k in self.old_offsets[a] as usize..self.old_offsets[a + 1] as usize {
                let (na, nb) = (new_of[a], new_of[self.old_neighbors[k] as usize]);
                let row = na.min(nb) as usize;
                filed[fill[row] as usize] = (na.max(nb), k as u32, na > nb);
                fill[row] += 1;
            }
        }
        for i in 0..n {
            let rows = &mut filed[start[i] as usize..start[i + 1] as usize];
            if rows.is_empty() {
                continue;
            }
            rows.sort_unstable_by_key(|e| e.0);
            let (b0, b1) = (
                self.nlist.offsets[i] as usize,
                self.nlist.offsets[i + 1] as usize,
            );
            let (old, new) = (&self.pair_hist, &mut self.pair_hist_new);
            for_shared_partners(
                rows,
                |e| e.0,
                &self.nlist.neighbors[b0..b1],
                |a, b| {
                    let (_, slot, swapped) = rows[a];
                    let mut h = old[slot as usize];
                    if swapped {
                        h[0] = -h[0];
                        h[1] = -h[1];
                        h[2] = -h[2];
                    }
                    new[b0 + b] = h;
                },
            );
        }
    }

    /// Rebuilds each particle's row of walls it may touch. A particle moves
    /// less than half the skin between neighbour rebuilds, and this runs at
    /// every one of them and whenever a wall was added or changed, so a
    /// wall at rest whose surface is beyond the adhesion range plus a whole
    /// skin cannot come into range before the next build. Its spring
    /// history is cleared here, as the force loop would clear it at this
    /// step for a wall out of range; results are those of checking every
    /// wall every step.
    fn build_wall_candidates(&mut self) {
        let margin = self.cfg.contact.adhesion_cutoff_m + self.cfg.skin_m;
        let nw = self.walls.len();
        self.wall_offsets.clear();
        self.wall_cands.clear();
        self.wall_offsets.push(0);
        for i in 0..self.pos.len() {
            if self.active[i] {
                for (w, wall) in self.walls.iter().enumerate() {
                    let moving = wall.velocity_m_s != [0.0; 3];
                    if moving || wall.distance(self.pos[i]).0 - self.radius[i] < margin {
                        self.wall_cands.push(w as u16);
                    } else {
                        self.wall_hist[i * nw + w] = [0.0; 6];
                    }
                }
            }
            self.wall_offsets.push(self.wall_cands.len() as u32);
        }
        self.walls_changed = false;
    }

    /// The first half kick and the drift. With `finish`, the previous
    /// step's forces are completed first (the forces that crossed chunks
    /// added, then its second half kick): the arithmetic of
    /// [`Simulation::finish_forces`] followed by this, in one pass over
    /// the particles instead of two.
    fn kick_drift(&mut self, finish: bool) {
        let n = self.pos.len();
        let par = self.parallel(n);
        let cl = chunk_len(n);
        let chunks = n.div_ceil(cl);
        self.chunk_disp2.resize(chunks, 0.0);
        let dt = self.cfg.dt_s;
        let g = self.cfg.gravity_m_s2;
        let domain = self.cfg.domain;
        let nlist = &self.nlist;
        let spills = &self.spills;
        let (inv_mass, inv_inertia, ext, fixed, active) = (
            &self.inv_mass,
            &self.inv_inertia,
            &self.ext_force,
            &self.fixed,
            &self.active,
        );
        let mut work: Vec<_> = self
            .pos
            .chunks_mut(cl)
            .zip(self.vel.chunks_mut(cl))
            .zip(self.omega.chunks_mut(cl))
            .zip(self.vpred.chunks_mut(cl))
            .zip(self.wpred.chunks_mut(cl))
            .zip(self.acc.chunks_mut(cl))
            .zip(self.chunk_disp2.iter_mut())
            .enumerate()
            .collect();
        let images = domain.images();
        let ref_pos = nlist.reference_positions();
        let f = |item: &mut DriftChunk<'_>| {
            let (c, ((((((p, v), w), vp), wp), acc), d2)) = item;
            let lo = *c * cl;
            let len = p.len();
            let hi = lo + len;
            if finish {
                add_spills(spills, *c, lo, acc);
            }
            // A particle added since the last build has no reference
            // position: the list must be rebuilt.
            if ref_pos.len() < hi {
                **d2 = f64::INFINITY;
            }
            // Every array cut to the chunk's length, so that the loop
            // below indexes them without bounds checks.
            let (v, w, vp, wp, acc) = (
                &mut v[..len],
                &mut w[..len],
                &mut vp[..len],
                &mut wp[..len],
                &acc[..len],
            );
            let refs = &ref_pos[lo.min(ref_pos.len())..hi.min(ref_pos.len())];
            let (active, fixed) = (&active[lo..hi], &fixed[lo..hi]);
            let (ext, inv_mass, inv_inertia) =
                (&ext[lo..hi], &inv_mass[lo..hi], &inv_inertia[lo..hi]);
            let mut worst = 0.0f64;
            for k in 0..len {
                if !active[k] {
                    continue;
                }
                if fixed[k] {
                    p[k] = add(p[k], scale(v[k], dt));
                    vp[k] = v[k];
                    wp[k] = w[k];
                } else {
                    let kick = Kick {
                        ext: ext[k],
                        inv_mass: inv_mass[k],
                        inv_inertia: inv_inertia[k],
                        g,
                        dt,
                    };
                    if finish {
                        kick.second_half(&acc[k], &mut v[k], &mut w[k]);
                    }
                    let a = kick.linear(&acc[k]);
                    let al = scale(acc[k].t, kick.inv_inertia);
                    let vh = add(v[k], scale(a, 0.5 * dt));
                    let wh = add(w[k], scale(al, 0.5 * dt));
                    p[k] = add(p[k], scale(vh, dt));
                    v[k] = vh;
                    w[k] = wh;
                    vp[k] = add(vh, scale(a, 0.5 * dt));
                    wp[k] = add(wh, scale(al, 0.5 * dt));
                }
                domain.wrap(&mut p[k]);
                if let Some(r) = refs.get(k) {
                    let d = images.delta(p[k], *r);
                    worst = worst.max(dot(d, d));
                }
            }
            **d2 = d2.max(worst);
        };
        if par {
            self.pool.install(|| work.par_iter_mut().for_each(f));
        } else {
            work.iter_mut().for_each(f);
        }
    }

    fn compute_forces(&mut self) {
        let n = self.pos.len();
        let par = self.parallel(n);
        let cl = chunk_len(n);
        let chunks = n.div_ceil(cl);
        let nw = self.walls.len();
        if self.spills.len() < chunks {
            self.spills.resize_with(chunks, Vec::new);
            self.chunk_wall_force.resize_with(chunks, Vec::new);
        }
        let dt = self.cfg.dt_s;
        let images = self.cfg.domain.images();
        let model = self.cfg.contact;
        let reach_extra = model.adhesion_cutoff_m;
        let (pos, vpred, wpred, radius, mass, active, walls) = (
            &self.pos,
            &self.vpred,
            &self.wpred,
            &self.radius,
            &self.mass,
            &self.active,
            &self.walls,
        );
        // Each wall's coefficients, resolved once per step rather than per
        // contact.
        let wall_inter: Vec<Interaction> = walls
            .iter()
            .map(|w| match w.grip {
                Some(g) => Interaction {
                    friction: g.friction,
                    rolling_friction: g.rolling_friction,
                    pull_off_per_radius_n_m: g.adhesion * model.wall.pull_off_per_radius_n_m,
                },
                None => model.wall,
            })
            .collect();
        let wall_inter = &wall_inter;
        let offsets = &self.nlist.offsets;
        let neighbors = &self.nlist.neighbors;
        let (reach2, consts) = (&self.pair_reach2, &self.pair_consts);
        let (wall_offsets, wall_cands) = (&self.wall_offsets, &self.wall_cands);
        // Split the per-chunk mutable state.
        struct Work<'a> {
            lo: usize,
            acc: &'a mut [Accum],
            hist: &'a mut [[f64; 6]],
            whist: &'a mut [[f64; 6]],
            spill: &'a mut Vec<Vec<Spill>>,
            wforce: &'a mut Vec<[f64; 3]>,
        }
        let mut work: Vec<Work> = Vec::with_capacity(chunks);
        {
            let mut acc = &mut self.acc[..];
            let mut hist = &mut self.pair_hist[..];
            let mut whist = &mut self.wall_hist[..];
            let mut spills = self.spills.iter_mut();
            let mut wf = self.chunk_wall_force.iter_mut();
            for c in 0..chunks {
                let lo = c * cl;
                let hi = ((c + 1) * cl).min(n);
                let (a, ar) = std::mem::take(&mut acc).split_at_mut(hi - lo);
                acc = ar;
                let pairs = (offsets[hi] - offsets[lo]) as usize;
                let (h, hr) = std::mem::take(&mut hist).split_at_mut(pairs);
                hist = hr;
                let (wh, whr) = std::mem::take(&mut whist).split_at_mut((hi - lo) * nw);
                whist = whr;
                work.push(Work {
                    lo,
                    acc: a,
                    hist: h,
                    whist: wh,
                    spill: spills.next().expect("spill per chunk"),
                    wforce: wf.next().expect("wall force per chunk"),
                });
            }
        }
        let body = |w: &mut Work| {
            let lo = w.lo;
            let hi = lo + w.acc.len();
            let base = offsets[lo] as usize;
            w.spill.resize_with(chunks, Vec::new);
            w.spill.iter_mut().for_each(Vec::clear);
            w.wforce.clear();
            w.wforce.resize(nw, [0.0; 3]);
            w.acc.iter_mut().for_each(|a| *a = Accum::default());
            // Separations and squared distances of up to 64 listed partners.
            let mut seps = [[0.0f64; 4]; 64];
            // Of those in reach: the overlap, the inverse distance and the
            // overlap's roots.
            let mut geo = [[0.0f64; 4]; 64];
            for i in lo..hi {
                if !active[i] {
                    continue;
                }
                let (pi, vi, wi, ri, mi) = (pos[i], vpred[i], wpred[i], radius[i], mass[i]);
                let mut fi = [0.0; 3];
                let mut ti = [0.0; 3];
                let (r0, r1) = (offsets[i] as usize, offsets[i + 1] as usize);
                // The row's partners, reaches, constants and histories, in
                // blocks of up to 64.
                let mut k0 = r0;
                while k0 < r1 {
                    let m = (r1 - k0).min(64);
                    let k1 = k0 + m;
                    let row = &neighbors[k0..k1];
                    let row_consts = &consts[k0..k1];
                    let row_hist = &mut w.hist[k0 - base..k1 - base];
                    // Whether a listed pair is in reach is a coin toss to
                    // the branch predictor, so the test is a bit mask taken
                    // without a branch; the pairs in reach are then
                    // visited bit by bit, in list order.
                    let mut reach = 0u64;
                    for (t, ((sep, &j), &r2)) in
                        seps.iter_mut().zip(row).zip(&reach2[k0..k1]).enumerate()
                    {
                        let d = images.delta(pi, pos[j as usize]);
                        let dist2 = dot(d, d);
                        *sep = [d[0], d[1], d[2], dist2];
                        reach |= u64::from(dist2 < r2) << t;
                    }
                    k0 = k1;
                    let all = u64::MAX >> (64 - m);
                    let mut apart = !reach & all;
                    while apart != 0 {
                        row_hist[apart.trailing_zeros() as usize] = [0.0; 6];
                        apart &= apart - 1;
                    }
                    // The distances and roots of every pair in reach first:
                    // their square roots and divisions then overlap in the
                    // processor instead of each contact below waiting for
                    // its own.
                    let mut bits = reach;
                    while bits != 0 {
                        let t = bits.trailing_zeros() as usize;
                        bits &= bits - 1;
                        let dist = seps[t][3].sqrt();
                        let overlap = ri + radius[row[t] as usize] - dist;
                        let r = model.overlap_roots(overlap);
                        geo[t] = [overlap, 1.0 / dist, r.sqrt, r.fourth];
                    }
                    while reach != 0 {
                        let t = reach.trailing_zeros() as usize;
                        reach &= reach - 1;
                        let j = row[t] as usize;
                        let h = &mut row_hist[t];
                        let [dx, dy, dz, _] = seps[t];
                        let d = [dx, dy, dz];
                        let pc = &row_consts[t];
                        let rj = radius[j];
                        let [overlap, inv_dist, sqrt, fourth] = geo[t];
                        let nrm = scale(d, inv_dist);
                        let (vj, wj) = (vpred[j], wpred[j]);
                        let spin = add(scale(wi, ri), scale(wj, rj));
                        let v_rel = sub(sub(vi, vj), cross(spin, nrm));
                        let st = ContactState {
                            n: nrm,
                            overlap_m: overlap,
                            v_rel,
                            omega_rel: sub(wi, wj),
                        };
                        let roots = OverlapRoots { sqrt, fourth };
                        let cf = model.interact_rooted(&model.particle, pc, &st, &roots, h, dt);
                        fi = add(fi, cf.force);
                        ti = add(ti, sub(cf.rolling_torque, scale(cf.lever, ri)));
                        // The partner's share: −F, and −R_j (n × F_t) minus
                        // the rolling torque (a − b is a + (−b), exactly).
                        let tj = add(scale(cf.lever, rj), cf.rolling_torque);
                        if j < hi {
                            let a = &mut w.acc[j - lo];
                            a.f = sub(a.f, cf.force);
                            a.t = sub(a.t, tj);
                        } else {
                            w.spill[j / cl].push(Spill {
                                j: j as u32,
                                f: scale(cf.force, -1.0),
                                t: scale(tj, -1.0),
                            });
                        }
                    }
                }
                let (c0, c1) = (wall_offsets[i] as usize, wall_offsets[i + 1] as usize);
                for &wk in &wall_cands[c0..c1] {
                    let wk = usize::from(wk);
                    let wall = &walls[wk];
                    let h = &mut w.whist[(i - lo) * nw + wk];
                    let (dist, nrm) = wall.distance(pi);
                    let overlap = ri - dist;
                    if overlap <= -reach_extra {
                        *h = [0.0; 6];
                        continue;
                    }
                    let v_rel = sub(sub(vi, wall.velocity_m_s), cross(scale(wi, ri), nrm));
                    let st = ContactState {
                        n: nrm,
                        overlap_m: overlap,
                        v_rel,
                        omega_rel: wi,
                    };
                    let inter = &wall_inter[wk];
                    let pc = model.pair_consts(ri, mi, inter);
                    let cf = model.interact(inter, &pc, &st, h, dt);
                    fi = add(fi, cf.force);
                    ti = add(ti, sub(cf.rolling_torque, scale(cf.lever, ri)));
                    w.wforce[wk] = sub(w.wforce[wk], cf.force);
                }
                let a = &mut w.acc[i - lo];
                a.f = add(a.f, fi);
                a.t = add(a.t, ti);
            }
        };
        if par {
            self.pool.install(|| work.par_iter_mut().for_each(body));
        } else {
            work.iter_mut().for_each(body);
        }
        drop(work);
        for f in self.wall_force.iter_mut() {
            *f = [0.0; 3];
        }
        for c in 0..chunks {
            for (wk, f) in self.chunk_wall_force[c].iter().enumerate() {
                self.wall_force[wk] = add(self.wall_force[wk], *f);
            }
        }
    }

    /// Adds the forces that crossed chunk boundaries, then (if `kick`) the
    /// second half kick.
    fn finish_forces(&mut self, kick: bool) {
        let n = self.pos.len();
        let par = self.parallel(n);
        let cl = chunk_len(n);
        let dt = self.cfg.dt_s;
        let g = self.cfg.gravity_m_s2;
        let spills = &self.spills;
        let (inv_mass, inv_inertia, ext, fixed, active) = (
            &self.inv_mass,
            &self.inv_inertia,
            &self.ext_force,
            &self.fixed,
            &self.active,
        );
        let acc = &mut self.acc;
        let vel = &mut self.vel;
        let omega = &mut self.omega;
        let mut work: Vec<_> = acc
            .chunks_mut(cl)
            .zip(vel.chunks_mut(cl))
            .zip(omega.chunks_mut(cl))
            .enumerate()
            .collect();
        let body = |item: &mut KickChunk<'_>| {
            let (t, ((a, v), w)) = item;
            let t = *t;
            let lo = t * cl;
            add_spills(spills, t, lo, a);
            if !kick {
                return;
            }
            for k in 0..a.len() {
                let i = lo + k;
                if !active[i] || fixed[i] {
                    continue;
                }
                let kick = Kick {
                    ext: ext[i],
                    inv_mass: inv_mass[i],
                    inv_inertia: inv_inertia[i],
                    g,
                    dt,
                };
                kick.second_half(&a[k], &mut v[k], &mut w[k]);
            }
        };
        if par {
            self.pool.install(|| work.par_iter_mut().for_each(body));
        } else {
            work.iter_mut().for_each(body);
        }
    }
}
