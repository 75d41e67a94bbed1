//! Surface tension and adhesion (Akinci et al. 2013): the cohesion kernel between water
//! particles and the adhesion kernel towards the boundary.

/// The constant of the Akinci et al. (2013) adhesion kernel, `A(r) = 0.007 / h^3.25
/// (-4 r^2 / h + 6 r - 2 h)^(1/4)` for `h / 2 < r <= h`.
pub(super) const ADHESION_SCALE: f32 = 0.007;

/// The shape of the adhesion kernel at unit support, `(-4 q^2 + 6 q - 2)^(1/4)` on
/// `0.5 < q <= 1`, zero elsewhere (so `A(r) = 0.007 / h^3 adhesion_shape(r / h)`).
pub(super) fn adhesion_shape(q: f64) -> f64 {
    if q > 0.5 && q <= 1.0 {
        (-4.0 * q * q + 6.0 * q - 2.0).max(0.0).sqrt().sqrt()
    } else {
        0.0
    }
}

/// [`adhesion_shape`] in f32, for the per-pair sums.
#[inline]
pub(super) fn adhesion_shape32(q: f32) -> f32 {
    adhesion_shape(q as f64) as f32
}

/// The Akinci et al. (2013) cohesion kernel of support `h`, 1/m^3:
/// `32 / (pi h^9) (h - r)^3 r^3` for `h / 2 < r <= h`, `32 / (pi h^9) (2 (h - r)^3 r^3 -
/// h^6 / 64)` for `0 < r <= h / 2`, zero beyond (negative near 0: close pairs repel).
#[inline]
pub(super) fn cohesion(r: f32, h: f32) -> f32 {
    // In units of h: 32 / (pi h^3) c(q), c(q) = (1 - q)^3 q^3 (or 2 (1 - q)^3 q^3 - 1 / 64).
    let q = r / h;
    if q <= 0.0 || q > 1.0 {
        return 0.0;
    }
    let k = 32.0 / (std::f32::consts::PI * h * h * h);
    let a = (1.0 - q) * q;
    let c = a * a * a;
    if 2.0 * q > 1.0 {
        k * c
    } else {
        k * (2.0 * c - 1.0 / 64.0)
    }
}
