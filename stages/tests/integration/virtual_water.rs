//! Invariants of the virtual-water transfer (Sec. 5) on random lattices.

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::lattice::FACES;
use icemelt_framework::{FieldSpec, Lattice, Store};
use icemelt_stages::phase::virtual_water_transfer::{
    fluxes, Downhill, Rates, VirtualWaterTransfer,
};
use proptest::prelude::*;

const N: i32 = 5;

/// Builds a store with particles in the occupied cells, inserted in `order`.
fn build(occupied: &[bool], order: &[usize]) -> Store {
    let mut s = Store::new();
    s.register(FieldSpec::f32("x", "-", "unused", 0.0)).unwrap();
    s.set_lattice(Lattice::new([N as u32; 3], Vec3::ZERO, 1.0));
    for &l in order {
        if occupied[l] {
            let c = IVec3::new(l as i32 % N, (l as i32 / N) % N, l as i32 / (N * N));
            s.push(&[], Some(c)).unwrap();
        }
    }
    s
}

/// New Z per cell (linear index) after one step.
fn step(s: &Store, z_of_cell: &[f64], rates: Rates) -> (Vec<f64>, Vec<(IVec3, IVec3, f64)>) {
    let lat = s.lattice().unwrap();
    let n = s.len();
    let cell: Vec<Option<IVec3>> = (0..n).map(|p| s.cell_of(p)).collect();
    let holds: Vec<bool> = (0..n)
        .map(|p| FACES.iter().any(|&d| !lat.occupied(cell[p].unwrap() + d)))
        .collect();
    let z: Vec<f64> = (0..n)
        .map(|p| {
            if holds[p] {
                z_of_cell[lat.linear(cell[p].unwrap()).unwrap() as usize]
            } else {
                0.0
            }
        })
        .collect();
    let flows = fluxes(lat, &cell, &holds, &z, rates);
    let mut out = vec![0.0; z_of_cell.len()];
    for p in 0..n {
        out[lat.linear(cell[p].unwrap()).unwrap() as usize] = z[p];
    }
    let mut moved = vec![];
    for &(a, b, v) in &flows {
        let (ca, cb) = (cell[a as usize].unwrap(), cell[b as usize].unwrap());
        out[lat.linear(ca).unwrap() as usize] -= v;
        out[lat.linear(cb).unwrap() as usize] += v;
        moved.push((ca, cb, v));
    }
    (out, moved)
}

fn rates(dt: f64) -> Rates {
    Rates::new(
        &VirtualWaterTransfer {
            lambda_i: 0.3,
            lambda_ii: 0.6,
            lambda_iii: 0.9,
            type_iii: Downhill::AllSidesOpen,
        },
        dt,
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// Sum of Z is invariant (to f64 rounding), water never moves up, Z never goes negative,
    /// whatever the step length (lambda dt up to 50).
    #[test]
    fn conserves_never_rises_never_negative(
        occ in proptest::collection::vec(any::<bool>(), (N * N * N) as usize),
        z in proptest::collection::vec(0.0f64..1.0, (N * N * N) as usize),
        dt in 0.01f64..50.0,
    ) {
        let order: Vec<usize> = (0..occ.len()).collect();
        let s = build(&occ, &order);
        let z: Vec<f64> = z.iter().zip(&occ).map(|(v, o)| if *o { *v } else { 0.0 }).collect();
        let (before, after_flows) = {
            let (new, moved) = step(&s, &z, rates(dt));
            (new, moved)
        };
        let lat = s.lattice().unwrap();
        let held: f64 = (0..s.len()).map(|p| {
            let c = s.cell_of(p).unwrap();
            if FACES.iter().any(|&d| !lat.occupied(c + d)) { z[lat.linear(c).unwrap() as usize] } else { 0.0 }
        }).sum();
        let total: f64 = before.iter().sum();
        prop_assert!((total - held).abs() <= 1e-12 * held.max(1.0), "{total} vs {held}");
        prop_assert!(before.iter().all(|&v| v >= -1e-15), "negative Z");
        for (a, b, v) in after_flows {
            prop_assert!(b.y <= a.y, "water moved up from {a} to {b}");
            prop_assert!(v >= 0.0);
        }
    }

    /// The result does not depend on the order in which particles were stored.
    #[test]
    fn order_independent(
        occ in proptest::collection::vec(any::<bool>(), (N * N * N) as usize),
        z in proptest::collection::vec(0.0f64..1.0, (N * N * N) as usize),
        seed in any::<u64>(),
    ) {
        let order: Vec<usize> = (0..occ.len()).collect();
        let mut shuffled = order.clone();
        let mut x = seed | 1;
        for i in (1..shuffled.len()).rev() {
            x ^= x << 13; x ^= x >> 7; x ^= x << 17;
            shuffled.swap(i, (x % (i as u64 + 1)) as usize);
        }
        let (a, _) = step(&build(&occ, &order), &z, rates(0.5));
        let (b, _) = step(&build(&occ, &shuffled), &z, rates(0.5));
        for (x, y) in a.iter().zip(&b) {
            prop_assert!((x - y).abs() <= 1e-15 * x.abs().max(1.0));
        }
    }
}

/// The three types on a hand-made shape: a 2-high step.
#[test]
fn types_follow_the_paper() {
    // Column at x = 2 two cells high, a floor row at y = 0 along x.
    let mut occ = vec![false; (N * N * N) as usize];
    let lin = |x: i32, y: i32, z: i32| (x + N * (y + N * z)) as usize;
    for x in 0..N {
        occ[lin(x, 0, 2)] = true;
    }
    occ[lin(2, 1, 2)] = true;
    occ[lin(2, 2, 2)] = true;
    let order: Vec<usize> = (0..occ.len()).collect();
    let s = build(&occ, &order);
    let mut z = vec![0.0; occ.len()];
    z[lin(2, 2, 2)] = 1.0;
    let (_, moved) = step(&s, &z, rates(1.0));
    // The top of the column has no side neighbours: Type III straight down, 0.9 of it.
    assert_eq!(moved.len(), 1);
    assert_eq!(
        (moved[0].0, moved[0].1),
        (IVec3::new(2, 2, 2), IVec3::new(2, 1, 2))
    );
    assert!((moved[0].2 - 0.9).abs() < 1e-6, "{moved:?}");
    // From (2, 1, 2): side cells (1,1,2), (3,1,2) empty -> Type II to (1,0,2), (3,0,2);
    // (2,1,1), (2,1,3) empty but nothing diagonally below there; no Type III (nothing below is
    // reachable: (2, 0, 2) is below, but all four side cells are empty, so Type III too).
    let mut z = vec![0.0; occ.len()];
    z[lin(2, 1, 2)] = 1.0;
    let (after, moved) = step(&s, &z, rates(1.0));
    let targets: Vec<IVec3> = moved.iter().map(|m| m.1).collect();
    assert!(targets.contains(&IVec3::new(1, 0, 2)) && targets.contains(&IVec3::new(3, 0, 2)));
    assert!(targets.contains(&IVec3::new(2, 0, 2)));
    // 0.6 + 0.6 + 0.9 > 1: scaled so exactly all of it leaves, none is created.
    assert!(after[lin(2, 1, 2)].abs() < 1e-12);
    assert!((after.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    // Type I on the floor row: towards less water only, at 0.3 * difference.
    let mut z = vec![0.0; occ.len()];
    z[lin(0, 0, 2)] = 1.0;
    z[lin(1, 0, 2)] = 0.5;
    let (_, moved) = step(&s, &z, rates(1.0));
    let m: Vec<_> = moved
        .iter()
        .filter(|m| m.0 == IVec3::new(0, 0, 2))
        .collect();
    assert_eq!(m.len(), 1);
    assert!(
        (m[0].2 - 0.2 * 0.5).abs() < 1e-6,
        "Type I rate capped at 1/5: {}",
        m[0].2
    );
}
