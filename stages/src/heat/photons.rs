//! Photon tracing through the ice lattice, shared by the radiation stages (paper Sec. 4,
//! Eq. 1). Photons are traced by a voxel DDA [Amanatides & Woo] and stop at the first
//! occupied voxel they enter, which is always an external particle; occluded particles get
//! nothing. Batches of photons draw from their own seeded stream and are merged in batch
//! order, so the result is the same on any thread count.

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::Lattice;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use rayon::prelude::*;

/// Photons per batch (one random stream each).
pub const BATCH: u32 = 4096;

/// Energy landed per particle and energy that escaped, J.
pub struct Tally {
    /// Energy per particle index.
    pub absorbed: Vec<f64>,
    /// Energy of photons that left the lattice or were not absorbed.
    pub escaped: f64,
}

/// Index of the first occupied voxel along the ray `o + t d` (t > 0), if any.
pub fn first_hit(lat: &Lattice, o: Vec3, d: Vec3) -> Option<u32> {
    let lo = lat.origin;
    let hi = lat.origin
        + Vec3::new(lat.dims[0] as f32, lat.dims[1] as f32, lat.dims[2] as f32) * lat.spacing;
    // Clip to the lattice box.
    let inv = d.recip();
    let t0 = (lo - o) * inv;
    let t1 = (hi - o) * inv;
    let tmin = t0.min(t1).max_element().max(0.0);
    let tmax = t0.max(t1).min_element();
    if tmin.partial_cmp(&tmax) != Some(std::cmp::Ordering::Less) && tmin != tmax {
        return None;
    }
    let start = o + d * (tmin + 1e-6 * lat.spacing);
    let mut c = lat.cell_of_point(start);
    let dims = IVec3::new(lat.dims[0] as i32, lat.dims[1] as i32, lat.dims[2] as i32);
    c = c.clamp(IVec3::ZERO, dims - IVec3::ONE);
    let step = IVec3::new(
        d.x.signum() as i32,
        d.y.signum() as i32,
        d.z.signum() as i32,
    );
    let next_boundary = |k: usize| {
        let b = lat.origin[k] + (c[k] + if d[k] > 0.0 { 1 } else { 0 }) as f32 * lat.spacing;
        if d[k] != 0.0 {
            (b - start[k]) / d[k]
        } else {
            f32::INFINITY
        }
    };
    let mut t_max = Vec3::new(next_boundary(0), next_boundary(1), next_boundary(2));
    let t_delta = (Vec3::splat(lat.spacing) * inv).abs();
    loop {
        if let Some(p) = lat.at(c) {
            return Some(p);
        }
        let k = if t_max.x < t_max.y && t_max.x < t_max.z {
            0
        } else if t_max.y < t_max.z {
            1
        } else {
            2
        };
        c[k] += step[k];
        if c[k] < 0 || c[k] >= dims[k] {
            return None;
        }
        t_max[k] += t_delta[k];
    }
}

/// Traces `n` photons of `energy` J each; `emit(rng)` returns a photon's origin and unit
/// direction. `absorptivity` of the ice takes that share of a landing photon; the rest escapes.
pub fn trace(
    lat: &Lattice,
    particles: usize,
    n: u32,
    energy: f64,
    absorptivity: f64,
    seed: impl Fn(u64) -> u64 + Sync,
    emit: impl Fn(&mut Pcg64Mcg) -> (Vec3, Vec3) + Sync,
) -> Tally {
    let batches = n.div_ceil(BATCH);
    let hits: Vec<Vec<u32>> = (0..batches)
        .into_par_iter()
        .map(|b| {
            let mut rng = Pcg64Mcg::seed_from_u64(seed(b as u64));
            let count = BATCH.min(n - b * BATCH);
            let mut v = Vec::with_capacity(count as usize);
            for _ in 0..count {
                let (o, d) = emit(&mut rng);
                v.push(first_hit(lat, o, d).unwrap_or(u32::MAX));
            }
            v
        })
        .collect();
    let mut absorbed = vec![0.0; particles];
    let mut escaped = 0.0;
    for p in hits.iter().flatten() {
        if *p == u32::MAX {
            escaped += energy;
        } else {
            absorbed[*p as usize] += energy * absorptivity;
            escaped += energy * (1.0 - absorptivity);
        }
    }
    Tally { absorbed, escaped }
}

/// A cosine-weighted direction around the unit normal `n` (a Lambertian emitter).
pub fn cosine_direction(rng: &mut Pcg64Mcg, n: Vec3) -> Vec3 {
    let (u1, u2): (f32, f32) = (rng.random(), rng.random());
    let r = u1.sqrt();
    let phi = 2.0 * std::f32::consts::PI * u2;
    let (t, b) = n.any_orthonormal_pair();
    (t * (r * phi.cos()) + b * (r * phi.sin()) + n * (1.0 - u1).max(0.0).sqrt()).normalize()
}

/// A uniform direction on the sphere.
pub fn sphere_direction(rng: &mut Pcg64Mcg) -> Vec3 {
    let (u1, u2): (f32, f32) = (rng.random(), rng.random());
    let z = 1.0 - 2.0 * u1;
    let r = (1.0 - z * z).max(0.0).sqrt();
    let phi = 2.0 * std::f32::consts::PI * u2;
    Vec3::new(r * phi.cos(), r * phi.sin(), z)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dda_hits_the_first_occupied_voxel_on_the_way() {
        let mut s = icemelt_framework::Store::new();
        s.register(icemelt_framework::FieldSpec::f32("x", "-", "-", 0.0))
            .unwrap();
        s.set_lattice(Lattice::new([8, 8, 8], Vec3::ZERO, 1.0));
        let far = s.push(&[], Some(IVec3::new(4, 6, 4))).unwrap();
        let near = s.push(&[], Some(IVec3::new(4, 2, 4))).unwrap();
        let lat = s.lattice().unwrap();
        // From above the lattice, straight down through x = z = 4.5.
        assert_eq!(
            first_hit(lat, Vec3::new(4.5, 20.0, 4.5), Vec3::NEG_Y),
            Some(far as u32)
        );
        // From below, up.
        assert_eq!(
            first_hit(lat, Vec3::new(4.5, -3.0, 4.5), Vec3::Y),
            Some(near as u32)
        );
        // Diagonal miss and a ray pointing away.
        assert_eq!(
            first_hit(lat, Vec3::new(0.5, 0.5, 0.5), Vec3::new(1.0, 0.0, 0.0)),
            None
        );
        assert_eq!(first_hit(lat, Vec3::new(4.5, 20.0, 4.5), Vec3::Y), None);
    }
}
