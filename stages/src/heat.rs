//! Sensible then latent heat (Sec. 4): below the melting point heat raises the temperature,
//! dT = dQ / (m c); at the melting point it accumulates as latent heat E_a. Heat removed takes
//! latent heat back first, then lowers the temperature.

use crate::compensated;

/// Ledger key: heat absorbed from all sources (air, radiation, contact), J; negative when lost.
pub const ENERGY_ABSORBED: &str = "energy_absorbed_J";
/// Ledger key: latent heat that has turned ice into water, J.
pub const LATENT_CONVERTED: &str = "latent_converted_J";

/// Adds `dq` joules to a particle of mass `m` (kg), specific heat `c` (J/(kg K)) and melting
/// point `tm` (K), updating its temperature (K, the compensated pair `t` + `t_lo`) and latent
/// heat `e` (J).
#[inline]
pub fn deposit(dq: f64, m: f64, c: f64, tm: f64, t: &mut f32, t_lo: &mut f32, e: &mut f32) {
    let mut tt = compensated::value(*t, *t_lo);
    let mut ee = *e as f64;
    deposit_f64(dq, m, c, tm, &mut tt, &mut ee);
    compensated::set(t, t_lo, tt);
    *e = ee as f32;
}

/// [`deposit`] on f64 working values.
#[inline]
pub fn deposit_f64(dq: f64, m: f64, c: f64, tm: f64, t: &mut f64, e: &mut f64) {
    let (mut tt, mut ee) = (*t, *e);
    if dq >= 0.0 {
        let room = if tt < tm { m * c * (tm - tt) } else { 0.0 };
        if dq <= room {
            tt += dq / (m * c);
        } else {
            if tt < tm {
                tt = tm;
            }
            ee += dq - room;
        }
    } else {
        let take = (-dq).min(ee);
        ee -= take;
        let rest = -dq - take;
        if rest > 0.0 && m > 0.0 {
            tt -= rest / (m * c);
        }
    }
    *t = tt;
    *e = ee;
}

/// Sensible energy relative to the melting point, J (negative below it).
#[inline]
pub fn sensible(m: f64, c: f64, tm: f64, t: f64) -> f64 {
    m * c * (t - tm)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warms_then_accumulates_latent_then_gives_it_back() {
        let (mut t, mut lo, mut e) = (263.15f32, 0.0f32, 0.0f32);
        deposit(2100.0 * 5.0, 1.0, 2100.0, 273.15, &mut t, &mut lo, &mut e);
        assert!((t - 268.15).abs() < 1e-3 && e == 0.0);
        deposit(
            2100.0 * 5.0 + 100.0,
            1.0,
            2100.0,
            273.15,
            &mut t,
            &mut lo,
            &mut e,
        );
        assert!(
            (t - 273.15).abs() < 1e-4 && (e - 100.0).abs() < 0.05,
            "{t} {e}"
        );
        deposit(
            -100.0 - 2100.0,
            1.0,
            2100.0,
            273.15,
            &mut t,
            &mut lo,
            &mut e,
        );
        assert!((t - 272.15).abs() < 1e-3 && e == 0.0);
    }
}
