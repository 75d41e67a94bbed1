//! Tests of the divergence-free solver: the kernel, the boundaries, resting columns, drops,
//! the dam break and the thread-count invariance.

use super::boundary::HalfSpace;
use super::*;

#[test]
fn the_cubic_kernel_integrates_to_one_and_its_gradient_is_minus_the_derivative() {
    let k = Cubic::new(0.1);
    let (n, step) = (60, 0.2 / 60.0);
    let mut sum = 0.0f64;
    for a in 0..n {
        for b in 0..n {
            for c in 0..n {
                let p =
                    Vec3::new(a as f32, b as f32, c as f32) * step - Vec3::splat(0.1 - 0.5 * step);
                sum += k.w(p.length()) as f64;
            }
        }
    }
    sum *= (step as f64).powi(3);
    assert!((sum - 1.0).abs() < 2e-3, "{sum}");
    let x = Vec3::new(0.03, 0.01, -0.02);
    let e = 1e-4;
    let fd = Vec3::new(
        k.w((x + Vec3::X * e).length()) - k.w((x - Vec3::X * e).length()),
        k.w((x + Vec3::Y * e).length()) - k.w((x - Vec3::Y * e).length()),
        k.w((x + Vec3::Z * e).length()) - k.w((x - Vec3::Z * e).length()),
    ) / (2.0 * e);
    assert!(
        (fd - k.grad(x)).length() < 1e-2 * fd.length(),
        "{fd} {}",
        k.grad(x)
    );
    // The fused evaluation of the lists is the two, bit for bit: at the centre, across
    // the kernel's joint at h / 2, at and beyond the support.
    for i in 0..=240 {
        let d = Vec3::new(0.6, -0.3, 0.74).normalize() * (i as f32 * 0.125 / 240.0);
        let (w, g) = k.w_grad(d, d.length_squared().sqrt());
        assert_eq!(w.to_bits(), k.w(d.length()).to_bits(), "w at {d}");
        assert_eq!(g, k.grad(d), "grad at {d}");
    }
}

/// Water particles in an open box `[0, w] x [0, inf) x [0, d]` (flat walls as volume
/// maps, a clamp GUARD spacings inside them as the collision guard).
pub(crate) struct Tank {
    pub x: Vec<Vec3>,
    pub v: Vec<Vec3>,
    pub rho: Vec<f32>,
    pub kappa: Vec<f32>,
    pub kappa_v: Vec<f32>,
    pub s: f32,
    pub w: f32,
    pub d: f32,
    pub nu: f32,
    pub gamma: f32,
    pub beta: f32,
    /// Contact-line friction, 1/s.
    pub friction: f32,
    pub tol: Tolerances,
    /// Gravity, m/s^2 (down).
    pub g: f32,
    pub t: f32,
    /// The last substep's length, s, and stats.
    pub dt: f32,
    pub stats: SolveStats,
}

impl Tank {
    /// A block of `nx x ny x nz` particles of spacing `s` in the tank's corner, 0.585
    /// spacings from the walls (where the walls' share balances the lattice's).
    pub fn block((nx, ny, nz): (usize, usize, usize), s: f32, w: f32, d: f32) -> Tank {
        let mut x = vec![];
        for j in 0..ny {
            for k in 0..nz {
                for i in 0..nx {
                    x.push(Vec3::new(i as f32 + 0.585, j as f32 + 0.585, k as f32 + 0.585) * s);
                }
            }
        }
        Tank::new(x, s, w, d)
    }

    pub fn new(x: Vec<Vec3>, s: f32, w: f32, d: f32) -> Tank {
        let n = x.len();
        Tank {
            x,
            v: vec![Vec3::ZERO; n],
            rho: vec![1000.0; n],
            kappa: vec![0.0; n],
            kappa_v: vec![0.0; n],
            s,
            w,
            d,
            nu: 0.01,
            gamma: 0.0,
            beta: 0.0,
            friction: 0.0,
            tol: Tolerances {
                density: 1e-3,
                divergence: 1e-3,
                max_iterations: 200,
            },
            g: 9.81,
            t: 0.0,
            dt: 0.0,
            stats: SolveStats::default(),
        }
    }

    /// Runs to time `until`, s.
    pub fn run(&mut self, until: f32) {
        let (s, w, d) = (self.s, self.w, self.d);
        let rho0 = 1000.0f32;
        let kernel = Cubic::new(2.0 * s);
        let top = self.x.iter().fold(0.0f32, |a, p| a.max(p.y)) * 2.0 + 10.0 * s;
        let walls = vec![
            Wall::new(Vec3::Y, 0.0),
            Wall::new(Vec3::X, 0.0),
            Wall::new(-Vec3::X, -w),
            Wall::new(Vec3::Z, 0.0),
            Wall::new(-Vec3::Z, -d),
        ];
        let (lo, hi) = (Vec3::splat(-0.1), Vec3::new(w + 0.1, top + 0.1, d + 0.1));
        let boundary = Boundary::walls(walls);
        let n = self.x.len();
        let mass = vec![rho0 * s * s * s; n];
        let accel = vec![Vec3::new(0.0, -self.g, 0.0); n];
        let step = Step {
            kernel,
            spacing: s,
            rho0,
            nu: self.nu,
            gamma: self.gamma,
            beta: self.beta,
            xsph: 0.0,
            friction: self.friction,
            full: super::lattice_neighbours(2.0),
            tol: self.tol,
            boundary: &boundary,
            lo,
            hi,
        };
        // The guard (as the stage's) stops the velocity into a wall it clamps, and keeps
        // the rest.
        let clamp = |_x0: Vec3, x1: Vec3, v: Vec3| {
            let c = x1.clamp(
                Vec3::splat(GUARD * s),
                Vec3::new(w - GUARD * s, top, d - GUARD * s),
            );
            let keep = Vec3::select(c.cmpeq(x1), Vec3::ONE, Vec3::ZERO);
            (c, v * keep)
        };
        while self.t < until - 1e-7 {
            let vmax = self.v.iter().fold(0.0f32, |a, u| a.max(u.length()));
            // Equal substeps to the end (no sliver of a step at the end).
            let cfl = max_step(0.4, s, vmax, 2.0 * s, step.nu, self.g);
            let left = until - self.t;
            let dt = left / (left / cfl).ceil();
            let mut f = Fluid {
                x: &mut self.x,
                v: &mut self.v,
                mass: &mass,
                accel: &accel,
                rho: &mut self.rho,
                kappa: &mut self.kappa,
                kappa_v: &mut self.kappa_v,
            };
            self.stats = substep(&step, &mut f, dt, &clamp);
            self.dt = dt;
            self.t += dt;
        }
    }

    /// Each particle's pressure of the last constant-density solve, `rho_0 kappa / dt^2`,
    /// Pa.
    pub fn pressure(&self) -> Vec<f32> {
        self.kappa
            .iter()
            .map(|k| 1000.0 * k / (self.dt * self.dt))
            .collect()
    }

    pub fn kinetic_energy_per_kg(&self) -> f32 {
        self.v.iter().map(|u| 0.5 * u.length_squared()).sum::<f32>() / self.v.len() as f32
    }
}

/// A column of water `nx x ny x nz` particles of spacing `s` resting in an open box just
/// wider than it, after `seconds`.
pub(crate) fn column(
    (nx, ny, nz): (usize, usize, usize),
    s: f32,
    seconds: f32,
    tol: Tolerances,
) -> Tank {
    let mut t = Tank::block(
        (nx, ny, nz),
        s,
        (nx as f32 + 0.17) * s,
        (nz as f32 + 0.17) * s,
    );
    t.tol = tol;
    t.run(seconds);
    t
}

#[test]
fn a_resting_column_keeps_its_rest_density_and_comes_to_rest() {
    let tol = Tolerances {
        density: 1e-3,
        divergence: 1e-3,
        max_iterations: 200,
    };
    let tank = column((6, 16, 6), 0.01, 1.5, tol);
    let (x, v, rho, stats) = (&tank.x, &tank.v, &tank.rho, tank.stats);
    assert!(!stats.capped, "{stats:?}");
    let mut r: Vec<f32> = rho.iter().map(|r| r / 1000.0).collect();
    r.sort_by(f32::total_cmp);
    let p95 = r[r.len() * 95 / 100];
    let median = r[r.len() / 2];
    let ke: f32 = v.iter().map(|u| 0.5 * u.length_squared()).sum::<f32>() / v.len() as f32;
    let top = x.iter().fold(0.0f32, |a, p| a.max(p.y));
    eprintln!(
        "median {median} p95 {p95} max {} ke {ke} top {top} {stats:?}",
        r[r.len() - 1]
    );
    assert!(p95 <= 1.01, "p95 density {p95}");
    assert!((median - 1.0).abs() < 0.01, "median density {median}");
    assert!(ke < 1e-4, "kinetic energy per kg {ke}");
    // Incompressible: the column keeps its height (16 layers of 1 cm).
    assert!((top - 0.155).abs() < 0.01, "top {top}");
}

#[test]
fn a_substep_is_the_same_on_one_and_on_two_threads() {
    let tol = Tolerances {
        density: 1e-3,
        divergence: 1e-3,
        max_iterations: 100,
    };
    let on = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| column((5, 8, 5), 0.01, 0.05, tol))
    };
    let (a, b) = (on(1), on(2));
    assert!(
        a.x == b.x && a.v == b.v && a.rho == b.rho && a.kappa == b.kappa,
        "positions, velocities, densities or pressures differ"
    );
    assert_eq!(a.stats, b.stats);
}

#[test]
fn a_wall_takes_half_the_kernel_at_its_surface_and_none_beyond_the_support() {
    let half = HalfSpace::new();
    let (phi0, a0) = half.at(0.0);
    assert!((phi0 - 0.5).abs() < 1e-4, "{phi0}");
    assert_eq!(half.at(1.0), (0.0, 0.0));
    // a = -dphi/dq, by central differences.
    let q = 0.37;
    let fd = (half.at(q - 1e-3).0 - half.at(q + 1e-3).0) / 2e-3;
    assert!(
        (fd - half.at(q).1).abs() < 1e-2 * fd,
        "{fd} {}",
        half.at(q).1
    );
    assert!(a0 > half.at(0.5).1);
}

#[test]
fn a_resting_column_has_hydrostatic_pressure() {
    // 10 x 16 x 10 particles of 1 cm at a 0.01% density tolerance: p = rho_0 g (H - y)
    // below the free surface, with H the column's volume over the tank's floor area; the
    // pressure on the floor (the walls' pressure force over the floor area) rho_0 g H.
    let tol = Tolerances {
        density: 1e-4,
        divergence: 1e-3,
        max_iterations: 200,
    };
    let (nx, ny, nz, s) = (10, 16, 10, 0.01f32);
    let mut tank = Tank::block(
        (nx, ny, nz),
        s,
        (nx as f32 + 0.17) * s,
        (nz as f32 + 0.17) * s,
    );
    // A viscosity of 1e-3 m^2/s damps the settling (the rest state does not depend on it).
    (tank.tol, tank.nu) = (tol, 1e-3);
    tank.run(1.5);
    let p = tank.pressure();
    let area = tank.w * tank.d;
    let height = (nx * ny * nz) as f32 * s * s * s / area;
    let (rho0, g) = (1000.0f32, 9.81f32);
    // Away from the walls (2.5 spacings) and the free surface (two layers), the layer
    // means of the pressure against the hydrostatic law: a least-squares line p = p0 + b y.
    let (mut ys, mut ps) = (vec![], vec![]);
    for layer in 2..ny - 2 {
        let y0 = (layer as f32 + 0.085) * s;
        let sel: Vec<f32> = tank
            .x
            .iter()
            .zip(&p)
            .filter(|(x, _)| {
                x.y >= y0
                    && x.y < y0 + s
                    && x.x.min(tank.w - x.x) > 2.5 * s
                    && x.z.min(tank.d - x.z) > 2.5 * s
            })
            .map(|(_, p)| *p)
            .collect();
        let mean = sel.iter().sum::<f32>() / sel.len().max(1) as f32;
        ys.push((y0 + 0.5 * s) as f64);
        ps.push(mean as f64);
    }
    let k = ys.len() as f64;
    let (my, mp) = (ys.iter().sum::<f64>() / k, ps.iter().sum::<f64>() / k);
    let slope = ys
        .iter()
        .zip(&ps)
        .map(|(y, p)| (y - my) * (p - mp))
        .sum::<f64>()
        / ys.iter().map(|y| (y - my).powi(2)).sum::<f64>();
    // Where the line reaches zero: the free surface it implies.
    let surface = my - mp / slope;
    let mut r: Vec<f32> = tank.rho.iter().map(|r| r / rho0).collect();
    let mean_density = r.iter().map(|&r| r as f64).sum::<f64>() / r.len() as f64;
    r.sort_by(f32::total_cmp);
    eprintln!(
        "dp/dy {slope:.1} Pa/m against {:.1}; surface {surface:.4} m against {height:.4} m; density mean {mean_density:.5} median {} p95 {}; {:?}",
        -(rho0 * g), r[r.len() / 2], r[r.len() * 95 / 100], tank.stats
    );
    let median = r[r.len() / 2] as f64;
    // Below the free surface (a kernel's support under the highest particle; the surface
    // layers lack neighbours, as in any SPH).
    let top = tank.x.iter().fold(0.0f32, |a, x| a.max(x.y));
    let inner: Vec<f64> = tank
        .x
        .iter()
        .zip(&tank.rho)
        .filter(|(x, _)| x.y < top - 2.0 * s)
        .map(|(_, r)| (r / rho0) as f64)
        .collect();
    let mut off: Vec<f64> = inner.iter().map(|r| (r - 1.0).abs()).collect();
    off.sort_by(f64::total_cmp);
    let p99 = off[off.len() * 99 / 100];
    let lowest = inner.iter().copied().fold(f64::INFINITY, f64::min);
    let highest = inner.iter().copied().fold(0.0, f64::max);
    // The floor's pressure carries the column's weight (the pressure on the floor is
    // rho_0 g H), and the guard none of it.
    let weight = (nx * ny * nz) as f64 * (rho0 * s * s * s * g) as f64;
    let floor = tank.stats.boundary_force.y as f64 / weight;
    let guard = tank.stats.guard_impulse.y as f64 / (tank.dt as f64 * weight);
    eprintln!("density {lowest} .. {highest} (99% within {p99}); floor force / weight {floor}; guard {guard}");

    assert!((median - 1.0).abs() < 1e-3, "median density {median} rho_0");
    // Hydrostatic density: 99% of the particles below the surface within 0.1% of rho_0,
    // next to the walls and the floor too; the rest (at the floor's edges, where a particle
    // below rest density gets no push from the walls) within 0.3%.
    assert!(p99 < 1e-3, "99% of the densities within {p99} of rho_0");
    assert!(
        lowest > 1.0 - 3e-3 && highest < 1.0 + 3e-3,
        "density {lowest} .. {highest} rho_0"
    );
    assert!(
        (mean_density - 1.0).abs() < 1e-3,
        "mean density {mean_density} rho_0"
    );
    assert!(
        (floor - 1.0).abs() < 1e-3,
        "the floor carries {floor} of the weight"
    );
    assert!(
        guard.abs() < 1e-3,
        "the guard carries {guard} of the weight"
    );
    assert!(
        (slope / -(rho0 as f64 * g as f64) - 1.0).abs() < 0.01,
        "dp/dy {slope} Pa/m"
    );
    assert!(
        (surface - height as f64).abs() < 0.5 * s as f64,
        "surface {surface} m"
    );
}

/// The points of the cubic lattice of spacing `s` (m) centred at `c` within `r` spacings of
/// it: a drop.
fn ball(c: Vec3, r: f32, s: f32) -> Vec<Vec3> {
    let k = r.ceil() as i32;
    let mut x = vec![];
    for i in -k..=k {
        for j in -k..=k {
            for l in -k..=k {
                let o = Vec3::new(i as f32, j as f32, l as f32);
                if o.length() <= r {
                    x.push(c + o * s);
                }
            }
        }
    }
    x
}

/// A drop of `r` spacings of `s` (m) in zero gravity with the default tension coefficient,
/// relaxed, stretched by 8% along x and let go: the angular frequency (1/s) and damping
/// rate (1/s) of a damped cosine fitted to `<x^2> - <(y^2 + z^2) / 2>`, the fit's R^2, and
/// the drop's radius (m).
fn drop_oscillation(s: f32, r: f32, until: f32) -> (f64, f64, f64, f64) {
    let w = 4.0 * r * s + 0.1;
    let c = Vec3::splat(0.5 * w);
    let x = ball(c, r, s);
    let n = x.len();
    let gamma = crate::water::sph::DivergenceFree::default().surface_tension;
    let mut tank = Tank::new(x, s, w, w);
    (tank.nu, tank.gamma, tank.beta, tank.g) = (1e-3, gamma, 0.0, 0.0);
    tank.tol.divergence = 1e-2;
    // Relaxed from the lattice first (viscous), then stretched at rest.
    tank.run(0.5);
    let e = 1.08f32;
    let m = tank.x.iter().copied().sum::<Vec3>() / n as f32;
    for (p, v) in tank.x.iter_mut().zip(tank.v.iter_mut()) {
        let d = *p - m;
        *p = m + Vec3::new(d.x * e, d.y / e.sqrt(), d.z / e.sqrt());
        *v = Vec3::ZERO;
    }
    tank.kappa.iter_mut().for_each(|k| *k = 0.0);
    tank.kappa_v.iter_mut().for_each(|k| *k = 0.0);
    tank.nu = 1e-5;
    let t0 = tank.t;
    let dt = 0.005;
    let trace: Vec<(f64, f64)> = (1..=(until / dt) as usize)
        .map(|k| {
            tank.run(t0 + dt * k as f32);
            let m = tank.x.iter().copied().sum::<Vec3>() / n as f32;
            let y = tank
                .x
                .iter()
                .map(|p| {
                    let d = *p - m;
                    (d.x * d.x - 0.5 * (d.y * d.y + d.z * d.z)) as f64
                })
                .sum::<f64>()
                / n as f64;
            ((dt * k as f32) as f64, y)
        })
        .collect();
    assert_eq!(tank.x.len(), n);
    let radius = (n as f64 * (s as f64).powi(3) * 3.0 / (4.0 * std::f64::consts::PI)).cbrt();
    // y = exp(-l t) (a cos wt + b sin wt) + c: (w, l) on a grid, (a, b, c) by least
    // squares (normal equations, Cramer's rule).
    let omega0 = (8.0 * 0.072 / (1000.0 * radius.powi(3))).sqrt();
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let mut best = (f64::MAX, 0.0, 0.0);
    for iw in 1..=800 {
        let om = omega0 * iw as f64 / 200.0;
        for il in 0..60 {
            let l = il as f64 * 0.25;
            let basis = |t: f64| {
                let d = (-l * t).exp();
                [d * (om * t).cos(), d * (om * t).sin(), 1.0]
            };
            let (mut a, mut b) = ([[0.0f64; 3]; 3], [0.0f64; 3]);
            for &(t, y) in &trace {
                let f = basis(t);
                for p in 0..3 {
                    for q in 0..3 {
                        a[p][q] += f[p] * f[q];
                    }
                    b[p] += f[p] * y;
                }
            }
            let d0 = det(&a);
            if d0.abs() < 1e-300 {
                continue;
            }
            let coef: [f64; 3] = std::array::from_fn(|p| {
                let mut m2 = a;
                for q in 0..3 {
                    m2[q][p] = b[q];
                }
                det(&m2) / d0
            });
            let res: f64 = trace
                .iter()
                .map(|&(t, y)| {
                    let f = basis(t);
                    (y - (coef[0] * f[0] + coef[1] * f[1] + coef[2])).powi(2)
                })
                .sum();
            if res < best.0 {
                best = (res, om, l);
            }
        }
    }
    let mean = trace.iter().map(|p| p.1).sum::<f64>() / trace.len() as f64;
    let var: f64 = trace.iter().map(|p| (p.1 - mean).powi(2)).sum();
    (best.1, best.2, 1.0 - best.0 / var, radius)
}

/// Rayleigh (1879): a drop of radius R and surface tension sigma oscillates in its second
/// mode at `omega^2 = 8 sigma / (rho R^3)`. A drop of 5 spacings' radius (515 particles of
/// 5 mm, about the paper's scenes' water spacing) at the default gamma: the frequency of
/// the damped cosine fitted to its deformation gives the model's sigma, which should be
/// water's 0.072 N/m. Measured 0.086 N/m (gamma 0.05 gave 0.036, 0.09 gave 0.066). Akinci's
/// gamma is not a tension: the tension it makes goes as gamma rho_0 h^2, so this holds at
/// this resolution only (docs/water.md).
#[test]
fn a_drop_oscillates_at_rayleighs_frequency() {
    let (omega, damping, fit, radius) = drop_oscillation(0.005, 5.0, 2.5);
    let sigma = omega * omega * 1000.0 * radius.powi(3) / 8.0;
    eprintln!(
        "R {radius:.4} m: omega {omega:.2}/s, damping {damping:.2}/s, fit R^2 {fit:.3}, sigma {sigma:.4} N/m"
    );
    assert!(fit > 0.9, "not a damped oscillation (R^2 {fit})");
    assert!(
        (0.75 * 0.072..=1.3 * 0.072).contains(&sigma),
        "sigma {sigma} N/m (water: 0.072 N/m)"
    );
}

/// A ball of 3.5 spacings' radius (179 particles of 5 mm, 22 mL) a spacing above the floor of
/// a 20 cm tank, with the solver's default tension and adhesion and kinematic viscosity `nu`
/// (m^2/s): the tank, the ball's centre, the particle spacing and its radius in spacings.
fn drop_on_a_floor(nu: f32) -> (Tank, Vec3, f32, f32) {
    drop_of_radius(nu, 3.5)
}

/// [`drop_on_a_floor`] with a ball of `r` spacings.
fn drop_of_radius(nu: f32, r: f32) -> (Tank, Vec3, f32, f32) {
    let s = 0.005f32;
    let w = 40.0 * s;
    let c = Vec3::new(0.5 * w, (r + 1.0) * s, 0.5 * w);
    let mut tank = Tank::new(ball(c, r, s), s, w, w);
    let d = crate::water::sph::DivergenceFree::default();
    (tank.nu, tank.gamma, tank.beta) = (nu, d.surface_tension, d.adhesion);
    tank.tol.divergence = 1e-2;
    (tank, c, s, r)
}

#[test]
fn a_drop_on_a_floor_spreads_and_comes_to_rest() {
    let nu = crate::water::sph::DivergenceFree::default().kinematic_viscosity;
    let (mut tank, c, s, r) = drop_on_a_floor(nu);
    let n = tank.x.len();
    let radius = |t: &Tank| {
        t.x.iter()
            .map(|p| ((p.x - c.x).powi(2) + (p.z - c.z).powi(2)).sqrt())
            .fold(0.0f32, f32::max)
    };
    let r0 = radius(&tank);
    let mut trace = vec![];
    for k in 1..=30 {
        tank.run(0.1 * k as f32);
        trace.push(tank.kinetic_energy_per_kg());
    }
    let peak = trace.iter().cloned().fold(0.0f32, f32::max);
    let tail = trace[25..].iter().cloned().fold(0.0f32, f32::max);
    let top = tank.x.iter().fold(0.0f32, |a, p| a.max(p.y));
    eprintln!(
        "n {n} r0 {r0} r {} top {top} ke trace {trace:?}",
        radius(&tank)
    );
    assert_eq!(tank.x.len(), n);
    assert!(
        radius(&tank) > 1.3 * r0,
        "the drop did not spread: {r0} -> {}",
        radius(&tank)
    );
    assert!(
        tail < 1e-3 * peak,
        "kinetic energy in the last 0.5 s {tail} J/kg, peak {peak}"
    );
    assert!(top < 2.0 * r * s, "the drop is {top} m high");
}

/// A puddle's measures after a run: its radius about the drop's centre `c` (the farthest
/// particle's far side, m), the radius a real puddle of its volume has at 3.8 and 2.7 mm
/// thickness (contact angles 90 and 60 degrees), its pieces (links under 1.5 spacings) and its
/// top, m.
struct Puddle {
    radius: f32,
    real: (f32, f32),
    parts: Vec<usize>,
    top: f32,
    volume: f64,
}

fn puddle(tank: &Tank, c: Vec3, s: f32) -> Puddle {
    let volume = tank.x.len() as f64 * (s as f64).powi(3);
    let radius = tank
        .x
        .iter()
        .map(|p| ((p.x - c.x).powi(2) + (p.z - c.z).powi(2)).sqrt())
        .fold(0.0f32, f32::max)
        + 0.5 * s;
    let real = |thick: f64| (volume / (std::f64::consts::PI * thick)).sqrt() as f32;
    Puddle {
        radius,
        real: (real(3.8e-3), real(2.7e-3)),
        parts: pieces(&tank.x, 1.5 * s),
        top: tank.x.iter().fold(0.0f32, |a, p| a.max(p.y)),
        volume,
    }
}

/// The pieces the particles at `x` make when those closer than `link` (m) are joined, largest
/// first (union-find over all pairs).
fn pieces(x: &[Vec3], link: f32) -> Vec<usize> {
    fn root(p: &mut [usize], mut i: usize) -> usize {
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    let mut parent: Vec<usize> = (0..x.len()).collect();
    for i in 0..x.len() {
        for j in i + 1..x.len() {
            if (x[i] - x[j]).length() < link {
                let (a, b) = (root(&mut parent, i), root(&mut parent, j));
                parent[a] = b;
            }
        }
    }
    let mut size = vec![0usize; x.len()];
    for i in 0..x.len() {
        size[root(&mut parent, i)] += 1;
    }
    let mut out: Vec<usize> = size.into_iter().filter(|&n| n > 0).collect();
    out.sort_unstable_by(|a, b| b.cmp(a));
    out
}

/// A 22 mL ball of 5 mm particles collapsing onto a floor pools into one sheet, one particle
/// thick, at the radius a real puddle of that volume has: its thickness at rest is `2 l_c
/// sin(theta / 2)` (capillary length l_c = 2.7 mm), 2.7 to 3.8 mm for contact angles of 60 to
/// 90 degrees, so a radius of 4.3 to 5.1 cm. It needs a kinematic viscosity of 1e-3 m^2/s:
/// at the default 1e-4 (set by the dam break) the collapse spreads the sheet thinner than a
/// particle and it tears into 20 to 50 beads (docs/water.md, "Sheets, not beads").
#[test]
fn a_viscous_drop_on_a_floor_pools_into_one_sheet_of_a_real_puddles_radius() {
    let (mut tank, c, s, _) = drop_on_a_floor(1e-3);
    let n = tank.x.len();
    tank.run(3.0);
    let Puddle {
        radius,
        real: (lo, hi),
        parts,
        top,
        volume,
    } = puddle(&tank, c, s);
    let mut rho: Vec<f32> = tank.rho.iter().map(|r| r / 1000.0).collect();
    rho.sort_by(f32::total_cmp);
    eprintln!(
        "{n} particles ({:.1} mL): {} pieces (largest {:?}), radius {radius:.4} m (a real puddle: {lo:.4} to {hi:.4}), top {top:.4} m, density median {:.4}, ke {:.1e} J/kg",
        volume * 1e6,
        parts.len(),
        &parts[..parts.len().min(3)],
        rho[n / 2],
        tank.kinetic_energy_per_kg()
    );
    assert_eq!(parts.len(), 1, "beads, not a sheet: {parts:?}");
    assert!(top < 1.5 * s, "not one particle thick: top {top} m");
    assert!(
        (0.9 * lo..=1.1 * hi).contains(&radius),
        "radius {radius} m, a real puddle's {lo} to {hi} m"
    );
    assert!(rho[n / 2] > 0.97, "median density {} rho_0", rho[n / 2]);
    assert!(tank.kinetic_energy_per_kg() < 1e-5);
}

/// At the default viscosity, a free drop tears into beads as it spreads (20-50 pieces; the
/// sheet runs out thinner than one spacing). With the contact-line friction it pools into one
/// sheet, one particle thick, at rest; its radius is 10-20% above a real puddle's (a
/// monolayer of 5 mm particles is thicker than a 2.7-3.8 mm puddle). Two drop sizes, since
/// the tearing is chaotic.
#[test]
fn a_drop_at_the_default_viscosity_with_contact_friction_pools_into_one_sheet() {
    let nu = crate::water::sph::DivergenceFree::default().kinematic_viscosity;
    for r in [3.5f32, 3.0] {
        let (mut tank, c, s, _) = drop_of_radius(nu, r);
        tank.friction = FRICTION;
        let n = tank.x.len();
        tank.run(3.0);
        let Puddle {
            radius,
            real: (lo, hi),
            parts,
            top,
            volume,
        } = puddle(&tank, c, s);
        eprintln!(
            "{n} particles ({:.1} mL): {} pieces (largest {:?}), radius {radius:.4} m (a real puddle: {lo:.4} to {hi:.4}), top {top:.4} m, ke {:.1e} J/kg",
            volume * 1e6,
            parts.len(),
            &parts[..parts.len().min(3)],
            tank.kinetic_energy_per_kg()
        );
        assert_eq!(
            parts.len(),
            1,
            "{n} particles: beads, not a sheet: {parts:?}"
        );
        assert!(top < 1.5 * s, "not one particle thick: top {top} m");
        assert!(
            (0.9 * lo..=1.3 * hi).contains(&radius),
            "radius {radius} m, a real puddle's {lo} to {hi} m"
        );
        assert!(tank.kinetic_energy_per_kg() < 1e-5);
    }
}

#[test]
fn a_dam_break_front_follows_martin_and_moyce() {
    dam_break_against_martin_and_moyce(0.0);
}

/// The contact-line friction of `FRICTION` slows the dam break's tongue (one or two particles
/// thick at this spacing) but keeps its front inside the experiment's bound.
#[test]
fn a_dam_break_with_contact_friction_still_follows_martin_and_moyce() {
    dam_break_against_martin_and_moyce(FRICTION);
}

/// The contact-line friction the docs measure, 1/s.
const FRICTION: f32 = 20.0;

/// A 10 x 20 x 4 particle dam of width `a` = 2.25 in breaking along a floor, with the solver's
/// defaults and contact-line friction `friction` (1/s): the front, at eight times up to
/// `T = t sqrt(2 g / a)` = 3.3, stays within 10% of the range of Martin & Moyce's two series.
fn dam_break_against_martin_and_moyce(friction: f32) {
    use crate::measure::water_probe::{interpolate, MARTIN_MOYCE_1125, MARTIN_MOYCE_225};
    let a = 0.05715f32;
    let s = a / 10.0;
    let mut tank = Tank::block((10, 20, 4), s, 5.0 * a, 4.17 * s);
    // The solver's defaults (kinematic viscosity 1e-4 m^2/s, divergence tolerance 1%).
    (tank.nu, tank.tol.divergence) = (1e-4, 1e-2);
    tank.friction = friction;
    let scale = (2.0 * 9.81 / a).sqrt();
    let mut worst = 0.0f32;
    for &tt in &[0.85f32, 1.2, 1.6, 2.0, 2.3, 2.55, 2.95, 3.3] {
        tank.run(tt / scale);
        // The front: the farthest particle's far side.
        let z = (tank.x.iter().fold(0.0f32, |m, p| m.max(p.x)) + 0.5 * s) / a;
        // Martin & Moyce at a = 2.25 in and 1.125 in: the experiment's scatter.
        let lo = [
            interpolate(&MARTIN_MOYCE_225, tt as f64),
            interpolate(&MARTIN_MOYCE_1125, tt as f64),
        ];
        let known: Vec<f32> = lo.iter().flatten().map(|&z| z as f32).collect();
        let (min, max) = known
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &z| (a.min(z), b.max(z)));
        let off = if z < min {
            z / min - 1.0
        } else if z > max {
            z / max - 1.0
        } else {
            0.0
        };
        worst = worst.max(off.abs());
        eprintln!(
            "friction {friction}: T {tt}: Z {z:.3}, experiment {known:?}, outside by {off:+.3}"
        );
    }
    assert!(worst < 0.1, "front off the experiments by {worst}");
}

#[test]
fn the_ice_samples_give_a_slab_the_share_of_a_half_space() {
    // A slab of ice voxels of 5 mm, 4 cells deep, under a kernel of support 11.4 mm: the
    // samples' share at a height d above the slab's top face is the half space's phi(d / h).
    use icemelt_framework::glam::IVec3;
    use icemelt_framework::lattice::Lattice;
    let (a, h) = (0.005f32, 0.0114f32);
    let kernel = Cubic::new(h);
    let lat = Lattice::new([16, 8, 16], Vec3::ZERO, a);
    let mut x = vec![];
    for i in 0..16 {
        for j in 0..4 {
            for k in 0..16 {
                x.push(lat.centre(IVec3::new(i, j, k)));
            }
        }
    }
    let v = lattice_volume(a, kernel);
    let b = Boundary::uniform(x, v, vec![], Vec3::ZERO, Vec3::splat(0.08), h);
    let half = HalfSpace::new();
    for &d in &[0.0f32, 0.002, 0.004, 0.006, 0.009] {
        // Over a cell corner and over a cell centre.
        for &(px, pz) in &[(0.04f32, 0.04f32), (0.0425, 0.0425)] {
            let p = Vec3::new(px, 4.0 * a + d, pz);
            let share: f32 =
                b.x.iter()
                    .zip(&b.volume)
                    .map(|(q, v)| v * kernel.w((p - *q).length()))
                    .sum();
            let want = half.at(d / h).0;
            assert!(
                (share - want).abs() < 0.03,
                "at {d} m above the slab: share {share}, half space {want}"
            );
        }
    }
    // Incremental updates give what a fresh build gives, in the same order.
    let mut store = icemelt_framework::Store::new();
    store.set_lattice(lat);
    for i in 0..16 {
        for j in 0..4 {
            for k in 0..16 {
                store.push(&[], Some(IVec3::new(i, j, k))).unwrap();
            }
        }
    }
    let (lo, hi) = (Vec3::ZERO, Vec3::splat(0.08));
    let mut ice = IceBoundary::default();
    let (_, first) = ice.update(store.lattice().unwrap(), vec![], lo, hi, kernel);
    assert_eq!(first, 1024);
    // Three cells melt, one settles onto the top.
    let gone: Vec<usize> = [
        IVec3::new(3, 3, 3),
        IVec3::new(10, 3, 1),
        IVec3::new(0, 0, 0),
    ]
    .iter()
    .map(|&c| store.lattice().unwrap().at(c).unwrap() as usize)
    .collect();
    store.remove(&gone);
    store.push(&[], Some(IVec3::new(5, 4, 5))).unwrap();
    let lat = store.lattice().unwrap();
    let (kept, changed) = ice.update(lat, vec![], lo, hi, kernel);
    assert_eq!(changed, 4);
    let kept = kept.x.clone();
    let mut other = IceBoundary::default();
    let (fresh, _) = other.update(lat, vec![], lo, hi, kernel);
    assert_eq!(kept, fresh.x);
    assert_eq!(kept.len(), 1024 - 3 + 1);
    let (_, again) = ice.update(lat, vec![], lo, hi, kernel);
    assert_eq!(again, 0);
}
