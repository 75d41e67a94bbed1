//! The weakly compressible SPH pair sums on 4-lane vectors: each particle's partners within the
//! support, loaded four at a time and transposed, in fixed-size chunks so that the sums do not
//! depend on the thread count.

use crate::water::neighbours::{splat3, Columns, Grid};
use icemelt_framework::glam::{BVec4A, Mat4, Vec3, Vec4};
use rayon::prelude::*;

/// What one particle contributes to its neighbours' SPH forces, as two 4-lane vectors (the
/// force pass loads four partners' records and transposes them).
pub(super) struct Neighbour {
    /// Position, m (x, y, z), and pressure c_s^2 max(rho - rho_0, 0), Pa (w).
    pub(super) xp: Vec4,
    /// Velocity, m/s (x, y, z), and volume m / rho, m^3 (w).
    pub(super) vv: Vec4,
}

impl Neighbour {
    /// The record of a particle at `x` (m) with pressure `p` (Pa), velocity `v` (m/s) and
    /// volume `vol` (m^3).
    pub(super) fn new(x: Vec3, p: f32, v: Vec3, vol: f32) -> Neighbour {
        Neighbour {
            xp: x.extend(p),
            vv: v.extend(vol),
        }
    }
}

/// For each 4-bit lane mask, its set lanes in order (then padding): the density pass appends
/// the candidates within h of a group of four with one 4-wide store.
const PACKED_LANES: [[u32; 4]; 16] = {
    let mut table = [[0u32; 4]; 16];
    let mut mask = 0;
    while mask < 16 {
        let (mut lane, mut n) = (0, 0);
        while lane < 4 {
            if mask & (1 << lane) != 0 {
                table[mask][n] = lane as u32;
                n += 1;
            }
            lane += 1;
        }
        mask += 1;
    }
    table
};

/// Particles per task of the pair passes.
const PAIR_CHUNK: usize = 256;

/// Visits every pair of particles within `h` once, from the lower of its two slots in the
/// grid's sorted order, and adds what the pair gives to both particles: half the distance
/// computations of a per-particle gather.
///
/// The tasks are fixed runs of [`PAIR_CHUNK`] slots. Sorted by cell (x fastest, z slowest),
/// the partners above a slot lie less than one z-layer of cells after it, so each task adds
/// into a buffer of its own that spans its slots and that reach; the buffers are then summed
/// slot by slot in task order, so the sums are the same on any thread count.
#[derive(Default)]
pub(super) struct HalfPairs {
    /// One per task.
    tasks: Vec<PairTask>,
}

/// One task's partner lists and partial sums.
#[derive(Default)]
struct PairTask {
    /// First slot of the task.
    first: usize,
    /// The partners (slots above the particle's, within h) of each particle, one after another.
    flat: Vec<u32>,
    /// End of each particle's list in `flat`.
    ends: Vec<u32>,
    /// Partial densities of slots `first ..`.
    rho: Vec<f32>,
    /// Partial pressure and viscosity sums of slots `first ..`.
    forces: Vec<[Vec3; 2]>,
}

impl HalfPairs {
    /// Unscaled poly6 sums `sum_j m_j (h^2 - r_ij^2)^3` (self included) into `rho`, and the
    /// partner lists that [`HalfPairs::forces`] then reads. `x` must be in the grid's order.
    pub(super) fn densities(
        &mut self,
        grid: &Grid,
        (x, columns): (&[Vec3], &Columns),
        mass: &[f32],
        h: f32,
        rho: &mut [f32],
    ) {
        let n = x.len();
        self.tasks
            .resize_with(n.div_ceil(PAIR_CHUNK), PairTask::default);
        self.tasks.par_iter_mut().enumerate().for_each(|(t, task)| {
            let slots = t * PAIR_CHUNK..((t + 1) * PAIR_CHUNK).min(n);
            task.densities(slots, grid, (x, columns), mass, h)
        });
        rho.fill(0.0);
        gather_partials(rho, &self.tasks, |t| &t.rho, |a, b| *a += b);
    }

    /// Per slot, the unscaled sums `sum_j V_j (p_i + p_j) (h - r)^2 r_hat_ij` (pressure) and
    /// `sum_j V_j (h - r) (v_j - v_i)` (viscosity) over the partners found by the last
    /// [`HalfPairs::densities`].
    pub(super) fn forces(&mut self, me: &[Neighbour], h: f32) -> Vec<[Vec3; 2]> {
        self.tasks
            .par_iter_mut()
            .for_each(|task| task.forces(me, h));
        let mut out = vec![[Vec3::ZERO; 2]; me.len()];
        gather_partials(
            &mut out,
            &self.tasks,
            |t| &t.forces,
            |a, b| {
                a[0] += b[0];
                a[1] += b[1];
            },
        );
        out
    }
}

impl PairTask {
    /// [`HalfPairs::densities`] for the particles in `slots` (kept out of line, as is
    /// [`PairTask::forces`], so that profiles name the two passes).
    #[inline(never)]
    fn densities(
        &mut self,
        slots: std::ops::Range<usize>,
        grid: &Grid,
        (x, columns): (&[Vec3], &Columns),
        mass: &[f32],
        h: f32,
    ) {
        let h2 = h * h;
        let first = slots.start;
        self.first = first;
        self.ends.clear();
        self.rho.clear();
        // Three slots of slack: a last group of four may reach past the task's reach.
        self.rho
            .resize(grid.reach(x[slots.end - 1]) - first + 3, 0.0);
        let (h2v, zero, n) = (Vec4::splat(h2), Vec4::ZERO, x.len());
        let lane = Vec4::new(0.0, 1.0, 2.0, 3.0);
        let mut k = 0usize;
        for i in slots {
            let (xi, mi) = (x[i], mass[i]);
            let rows = grid.rows(xi).map(|r| r.start.max(i + 1)..r.end);
            let most = k + rows.iter().map(|r| r.len()).sum::<usize>();
            if self.flat.len() < most + 4 {
                self.flat.resize(most + 1024, 0);
            }
            let (centre, miv) = (splat3(xi), Vec4::splat(mi));
            // Four candidates at a time (a short last group masked): the partner's density
            // gets its term in place, the particle's own sum is kept in four lanes (added up
            // in a fixed order below).
            let mut lanes = Vec4::ZERO;
            let mut s = mi * (h2 * h2 * h2);
            let (rho, flat) = (&mut self.rho[..], &mut self.flat[..]);
            for run in rows.into_iter().filter(|r| !r.is_empty()) {
                let mut j = run.start;
                while j < run.end && j + 4 <= n {
                    let [dx, dy, dz] = columns.offsets4(j, centre);
                    let r2 = dx * dx + dy * dy + dz * dz;
                    let inside = lane.cmplt(Vec4::splat((run.end - j) as f32));
                    // Poly6 is exactly zero beyond h: every candidate is summed, and kept in
                    // the list only when within h (stored always, counted only when kept).
                    let q = Vec4::select(inside, (h2v - r2).max(zero), zero);
                    let w = q * q * q;
                    lanes += Vec4::from_slice(&mass[j..j + 4]) * w;
                    let o = &mut rho[j - first..j - first + 4];
                    (Vec4::from_slice(o) + miv * w).write_to_slice(o);
                    let within = (r2.cmplt(h2v) & inside).bitmask();
                    let picked = &PACKED_LANES[within as usize];
                    for (f, &l) in flat[k..k + 4].iter_mut().zip(picked) {
                        *f = j as u32 + l;
                    }
                    k += within.count_ones() as usize;
                    j += 4;
                }
                // The last slots of all, one at a time.
                for j in j..run.end {
                    let r2 = xi.distance_squared(x[j]);
                    let q = (h2 - r2).max(0.0);
                    let w = q * q * q;
                    s += mass[j] * w;
                    rho[j - first] += mi * w;
                    flat[k] = j as u32;
                    k += (r2 < h2) as usize;
                }
            }
            self.rho[i - first] += s + lanes.element_sum();
            self.ends.push(k as u32);
        }
        self.rho.truncate(self.rho.len() - 3);
    }

    /// [`HalfPairs::forces`] for this task's particles.
    #[inline(never)]
    fn forces(&mut self, me: &[Neighbour], h: f32) {
        let first = self.first;
        self.forces.clear();
        self.forces.resize(self.rho.len(), [Vec3::ZERO; 2]);
        let (hv, tiny) = (Vec4::splat(h), Vec4::splat(1e-9));
        let mut a = 0usize;
        for (i, &end) in (first..).zip(&self.ends) {
            let o = &me[i];
            let (ox, oy, oz, op) = splat4(o.xp);
            let (ovx, ovy, ovz, ovol) = splat4(o.vv);
            let [mut ax, mut ay, mut az, mut bx, mut by, mut bz] = [Vec4::ZERO; 6];
            // Four partners at a time; a short last group is filled with the particle itself,
            // whose lanes are masked to zero.
            for group in self.flat[a..end as usize].chunks(4) {
                let js: [usize; 4] =
                    std::array::from_fn(|l| group.get(l).map_or(i, |&j| j as usize));
                let [x, y, z, p] = transpose(js.map(|j| me[j].xp));
                let [vx, vy, vz, vol] = transpose(js.map(|j| me[j].vv));
                let (dx, dy, dz) = (ox - x, oy - y, oz - z);
                let r = (dx * dx + dy * dy + dz * dz).map(f32::sqrt);
                let valid = Vec4::select(
                    BVec4A::new(true, group.len() > 1, group.len() > 2, group.len() > 3),
                    Vec4::ONE,
                    Vec4::ZERO,
                );
                let q = (hv - r) * valid;
                let apart = r.cmpgt(tiny);
                let inv = Vec4::ONE / r;
                let (ux, uy, uz) = (
                    Vec4::select(apart, dx * inv, Vec4::ZERO),
                    Vec4::select(apart, dy * inv, Vec4::ONE),
                    Vec4::select(apart, dz * inv, Vec4::ZERO),
                );
                let s = (op + p) * q * q;
                let (tx, ty, tz) = (s * ux, s * uy, s * uz);
                let (wx, wy, wz) = (q * (vx - ovx), q * (vy - ovy), q * (vz - ovz));
                ax += vol * tx;
                ay += vol * ty;
                az += vol * tz;
                bx += vol * wx;
                by += vol * wy;
                bz += vol * wz;
                // Back to one vector per partner (lane l of each) for the partners' sums.
                let t = transpose([ovol * tx, ovol * ty, ovol * tz, Vec4::ZERO]);
                let w = transpose([ovol * wx, ovol * wy, ovol * wz, Vec4::ZERO]);
                for (l, &j) in js.iter().enumerate().take(group.len()) {
                    let other = &mut self.forces[j - first];
                    other[0] -= t[l].truncate();
                    other[1] -= w[l].truncate();
                }
            }
            let own = &mut self.forces[i - first];
            let sum = |a: Vec4, b: Vec4, c: Vec4| {
                Vec3::new(a.element_sum(), b.element_sum(), c.element_sum())
            };
            own[0] += sum(ax, ay, az);
            own[1] += sum(bx, by, bz);
            a = end as usize;
        }
    }
}

/// The four lanes of `v`, each splatted.
#[inline]
fn splat4(v: Vec4) -> (Vec4, Vec4, Vec4, Vec4) {
    (
        Vec4::splat(v.x),
        Vec4::splat(v.y),
        Vec4::splat(v.z),
        Vec4::splat(v.w),
    )
}

/// Four records as four lane vectors: x of each, then y, z and w.
#[inline]
fn transpose(rows: [Vec4; 4]) -> [Vec4; 4] {
    let m = Mat4::from_cols(rows[0], rows[1], rows[2], rows[3]).transpose();
    [m.x_axis, m.y_axis, m.z_axis, m.w_axis]
}

/// Adds every task's partial sums into `out`, slot by slot in task order (parallel over runs
/// of [`PAIR_CHUNK`] output slots).
fn gather_partials<T: Copy + Send + Sync>(
    out: &mut [T],
    tasks: &[PairTask],
    part: impl Fn(&PairTask) -> &[T] + Sync,
    add: impl Fn(&mut T, T) + Sync,
) {
    out.par_chunks_mut(PAIR_CHUNK)
        .enumerate()
        .for_each(|(k, run)| {
            let (lo, hi) = (k * PAIR_CHUNK, k * PAIR_CHUNK + run.len());
            for task in &tasks[..=k] {
                let p = part(task);
                let (a, b) = (lo.max(task.first), hi.min(task.first + p.len()));
                for s in a..b {
                    add(&mut run[s - lo], p[s - task.first]);
                }
            }
        });
}
