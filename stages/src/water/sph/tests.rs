//! Tests of the weakly compressible path and its 4-lane pair kernels.

use super::*;
use rand::{Rng, SeedableRng};

/// Random particles in a box, about 33 within `h` of each, sorted into a grid of cell `h`.
fn cloud(n: usize, h: f32) -> (Grid, Vec<Vec3>, Vec<f32>, Vec<Neighbour>) {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
    let side = (n as f32 / 8.0).cbrt() * h;
    let pts: Vec<Vec3> = (0..n)
        .map(|_| Vec3::new(rng.random(), rng.random(), rng.random()) * side)
        .collect();
    let grid = Grid::build(&pts, Vec3::ZERO, Vec3::splat(side), h);
    let x: Vec<Vec3> = grid.sorted.iter().map(|&k| pts[k as usize]).collect();
    let mass: Vec<f32> = (0..n).map(|_| rng.random_range(0.5..1.5)).collect();
    let me = x
        .iter()
        .map(|&x| {
            let p = rng.random_range(0.0..2.0);
            let v = Vec3::new(rng.random(), rng.random(), rng.random());
            Neighbour::new(x, p, v, rng.random_range(0.5..1.5))
        })
        .collect();
    (grid, x, mass, me)
}

#[test]
fn half_pairs_give_every_particle_the_sums_over_all_its_neighbours() {
    let (n, h) = (3000, 1.0f32);
    let (grid, x, mass, me) = cloud(n, h);
    let mut pairs = HalfPairs::default();
    let mut rho = vec![0.0; n];
    let mut columns = Columns::default();
    columns.fill(&x);
    pairs.densities(&grid, (&x, &columns), &mass, h, &mut rho);
    let sums = pairs.forces(&me, h);
    let mut counted = 0usize;
    for i in 0..n {
        let (mut r, mut p, mut v) = (0.0f64, [0.0f64; 3], [0.0f64; 3]);
        for j in 0..n {
            let d = x[i] - x[j];
            let dist = d.length();
            if dist >= h {
                continue;
            }
            r += mass[j] as f64 * ((h * h - dist * dist) as f64).powi(3);
            if i == j {
                continue;
            }
            counted += 1;
            let (a, b) = (&me[i], &me[j]);
            let q = (h - dist) as f64;
            for k in 0..3 {
                p[k] += (b.vv.w * (a.xp.w + b.xp.w) * d[k] / dist) as f64 * q * q;
                v[k] += (b.vv.w * (b.vv[k] - a.vv[k])) as f64 * q;
            }
        }
        assert!(
            (rho[i] as f64 - r).abs() <= 1e-5 * r,
            "density {i}: {} vs {r}",
            rho[i]
        );
        for k in 0..3 {
            assert!((sums[i][0][k] as f64 - p[k]).abs() < 1e-4, "pressure {i}");
            assert!((sums[i][1][k] as f64 - v[k]).abs() < 1e-4, "viscosity {i}");
        }
    }
    // The cloud is dense enough that the sums are not trivially zero.
    assert!(counted > 20 * n, "{counted} pairs");
}

#[test]
fn half_pairs_add_in_the_same_order_on_any_thread_count() {
    let (n, h) = (3000, 1.0f32);
    let (grid, x, mass, me) = cloud(n, h);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut pairs = HalfPairs::default();
            let mut rho = vec![0.0; n];
            let mut columns = Columns::default();
            columns.fill(&x);
            pairs.densities(&grid, (&x, &columns), &mass, h, &mut rho);
            let sums = pairs.forces(&me, h);
            let bits = |v: Vec3| v.to_array().map(f32::to_bits);
            let rho: Vec<u32> = rho.iter().map(|r| r.to_bits()).collect();
            let sums: Vec<_> = sums.iter().map(|s| (bits(s[0]), bits(s[1]))).collect();
            (rho, sums)
        })
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(5));
}
