//! Neumann's similarity solution of the one-phase Stefan problem (Carslaw & Jaeger 1959,
//! Sec. 11.2): ice at its melting point `T_m` melting from a face held at `T_m + dT`. The melt
//! is `s = 2 lambda sqrt(alpha t)` deep, with `lambda e^(lambda^2) erf(lambda) = St / sqrt(pi)`
//! and `St = c_w dT / L`; the water's temperature is `T_m + dT (1 - erf(eta) / erf(lambda))`,
//! `eta = x / (2 sqrt(alpha t))`.

/// The root `lambda` of `lambda e^(lambda^2) erf(lambda) = St / sqrt(pi)` for Stefan number
/// `st >= 0` (0 for 0).
pub fn lambda(st: f64) -> f64 {
    if st <= 0.0 {
        return 0.0;
    }
    let f = |l: f64| l * (l * l).exp() * libm::erf(l) - st / std::f64::consts::PI.sqrt();
    let (mut lo, mut hi) = (0.0, 2.0);
    while f(hi) < 0.0 && hi < 64.0 {
        hi *= 2.0;
    }
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if f(mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The water layer's profile against a straight line from the face to the front, for Stefan
/// number `st`: `(flux, heat)` with `flux` the heat flux through the face over `k dT / s`
/// (`2 lambda / (sqrt(pi) erf(lambda))`, 1 + St / 6 + ...) and `heat` the layer's sensible
/// heat over `rho c dT s` (`(1 - e^(-lambda^2)) / (sqrt(pi) lambda erf(lambda))`, 1/2 - St /
/// 24 + ...). A straight line gives (1, 1/2): the water's heat is right to the first order in
/// St, but the face lets in too little heat by about St / 6, a front that lags by about
/// St / 12 of the layer's depth.
pub fn profile(st: f64) -> (f64, f64) {
    let l = lambda(st);
    if l < 1e-6 {
        return (1.0, 0.5);
    }
    let sp = std::f64::consts::PI.sqrt();
    let e = libm::erf(l);
    (2.0 * l / (sp * e), -(-l * l).exp_m1() / (sp * l * e))
}

/// The first cell's half cell next to the face, against a straight line: `R(z) = z^2 /
/// (sqrt(pi) z erf(z) + e^(-z^2) - 1)`, `z = lambda dx / s` with `s` the melt's depth. The
/// face's flux `k dT 2 lambda / (sqrt(pi) s erf(lambda))` over `k (dT - theta_1) / (dx / 2)`,
/// `theta_1` the profile's mean over the cell `[0, dx]` (1 + z^2 / 6 + ...).
pub fn half_cell(z: f64) -> f64 {
    if z < 1e-3 {
        return 1.0 + z * z / 6.0;
    }
    let den = std::f64::consts::PI.sqrt() * z * libm::erf(z) + (-z * z).exp_m1();
    z * z / den
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_root_solves_neumanns_equation_and_the_profile_matches_its_series() {
        let st = 4186.0 * 10.0 / 333.5e3;
        let l = lambda(st);
        assert!((l - 0.2455).abs() < 5e-4, "{l}");
        let r = l * (l * l).exp() * libm::erf(l) * std::f64::consts::PI.sqrt();
        assert!((r - st).abs() < 1e-12, "{r} {st}");
        for st in [1e-4, 1e-3, 1e-2] {
            let (flux, heat) = profile(st);
            assert!(
                (flux - (1.0 + st / 6.0)).abs() < st * st,
                "St {st}: flux {flux}"
            );
            assert!(
                (heat - (0.5 - st / 24.0)).abs() < st * st,
                "St {st}: heat {heat}"
            );
        }
        assert_eq!(profile(0.0), (1.0, 0.5));
        // The half cell: against the profile's own mean over the first cell, by quadrature.
        for (st, cells) in [(0.1255, 1.0), (0.1255, 2.5), (0.5, 1.3)] {
            let l = lambda(st);
            let theta = |x: f64| 1.0 - libm::erf(l * x / cells) / libm::erf(l);
            let n = 20000;
            let mean = (0..n)
                .map(|i| theta((i as f64 + 0.5) / n as f64))
                .sum::<f64>()
                / n as f64;
            let face = 2.0 * l / (std::f64::consts::PI.sqrt() * cells * libm::erf(l));
            let want = face * 0.5 / (1.0 - mean);
            let z = l / cells;
            assert!(
                (half_cell(z) - want).abs() < 1e-7,
                "{} {want}",
                half_cell(z)
            );
            assert!((half_cell(z) - (1.0 + z * z / 6.0)).abs() < z.powi(4));
        }
        // Energy: the heat through the face until depth s, the integral of k dT flux / s
        // with s = 2 lambda sqrt(alpha t), is rho c dT s flux / (2 lambda^2); it is the
        // latent heat and the layer's heat, rho s (L + c dT heat). Per rho s L:
        for st in [0.05, 0.1255, 0.5, 2.0] {
            let (flux, heat) = profile(st);
            let l = lambda(st);
            assert!(
                (flux * st / (2.0 * l * l) - (1.0 + st * heat)).abs() < 1e-9,
                "St {st}"
            );
        }
    }
}
