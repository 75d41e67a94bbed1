//! Conserved per-particle quantities (ice volume V, virtual water Z) as compensated f32
//! pairs: value = hi + lo. Particle data stays f32 (GPU-friendly) while repeated small updates
//! keep about 1e-14 relative accuracy per update (1e-9 after 1e5 updates in the worst case), so the total mass stays conserved to well below 1e-6
//! over thousands of steps (plain f32 rounding of correlated increments drifts by ~1e-6).

/// The value of a pair, in f64.
#[inline]
pub fn value(hi: f32, lo: f32) -> f64 {
    hi as f64 + lo as f64
}

/// Adds `d` to the pair.
#[inline]
pub fn add(hi: &mut f32, lo: &mut f32, d: f64) {
    set(hi, lo, value(*hi, *lo) + d);
}

/// Sets the pair to `v`.
#[inline]
pub fn set(hi: &mut f32, lo: &mut f32, v: f64) {
    let h = v as f32;
    *hi = h;
    *lo = (v - h as f64) as f32;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn many_small_adds_stay_exact() {
        let (mut hi, mut lo) = (1.5625e-8f32, 0.0f32);
        let mut plain = hi;
        let d = 1.234567e-12;
        for _ in 0..100_000 {
            add(&mut hi, &mut lo, d);
            plain += d as f32;
        }
        let exact = 1.5625e-8f32 as f64 + 100_000.0 * d;
        let err = ((value(hi, lo) - exact) / exact).abs();
        assert!(err < 1e-9, "pair error {err}");
        assert!(
            ((plain as f64 - exact) / exact).abs() > 1e-7,
            "plain f32 drifts (this is why pairs are used)"
        );
    }
}
