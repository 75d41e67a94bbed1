//! Sensible then latent heat (Sec. 4): below the melting point heat raises the temperature,
//! dT = dQ / (m c); at the melting point it accumulates as latent heat E_a. Heat removed takes
//! latent heat back first, then lowers the temperature.

use crate::support::compensated;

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
        } else if rest > 0.0 {
            // No ice mass (retained melt, `MeltCell`): the deficit stays as negative latent
            // heat, which its enthalpy counts.
            ee -= rest;
        }
    }
    *t = tt;
    *e = ee;
}

/// A lattice cell of the melt-layer model (`PhaseTransition.retain_melt`,
/// `Conduction.melt_layer`): its ice stays in place and its melt stays in its voxel as water
/// that conducts and warms above the melting point (the one-phase Stefan problem,
/// docs/method.md, Cases with known answers). The cell's state is its enthalpy relative to ice at the melting point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeltCell {
    /// Ice mass, kg.
    pub ice: f64,
    /// Water mass held in the voxel, kg.
    pub water: f64,
    /// Specific heat of the ice, J/(kg K).
    pub c: f64,
    /// Melting point, K.
    pub tm: f64,
    /// Latent heat of fusion, J/kg.
    pub latent: f64,
}

impl MeltCell {
    /// Heat still needed to melt the ice, J.
    pub fn to_melt(&self) -> f64 {
        self.ice * self.latent
    }

    /// Enthalpy, J, of temperature `t` (K) and latent heat `e` (J): ice below the melting
    /// point (water alone: supercooled water, no refreezing), latent heat at it, ice and water
    /// together as water above it.
    pub fn enthalpy(&self, t: f64, e: f64) -> f64 {
        if t < self.tm {
            let cap = if self.ice > 0.0 {
                self.ice * self.c
            } else {
                self.water * crate::support::constants::C_WATER
            };
            e + cap * (t - self.tm)
        } else {
            e + (self.ice + self.water) * crate::support::constants::C_WATER * (t - self.tm)
        }
    }

    /// Temperature (K) and latent heat (J) of enthalpy `h` (J): the inverse of
    /// [`MeltCell::enthalpy`] with `0 <= e <= to_melt()`.
    pub fn state(&self, h: f64) -> (f64, f64) {
        let melt = self.to_melt();
        if h < 0.0 {
            let cap = if self.ice > 0.0 {
                self.ice * self.c
            } else {
                self.water * crate::support::constants::C_WATER
            };
            if cap > 0.0 {
                (self.tm + h / cap, 0.0)
            } else {
                (self.tm, h)
            }
        } else if h <= melt {
            (self.tm, h)
        } else {
            let cap = (self.ice + self.water) * crate::support::constants::C_WATER;
            if cap > 0.0 {
                (self.tm + (h - melt) / cap, melt)
            } else {
                (self.tm, h)
            }
        }
    }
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
    fn a_melt_cell_melts_at_the_melting_point_then_warms_as_water() {
        let c = MeltCell {
            ice: 1.0,
            water: 0.0,
            c: 2100.0,
            tm: 273.15,
            latent: 333.5e3,
        };
        // Cold ice, melting ice, then water 10 K above the melting point.
        assert_eq!(c.state(-2100.0), (272.15, 0.0));
        assert_eq!(c.state(1000.0), (273.15, 1000.0));
        let (t, e) = c.state(333.5e3 + 41_860.0);
        assert!((t - 283.15).abs() < 1e-9 && e == 333.5e3, "{t} {e}");
        for h in [-5000.0, 0.0, 12.5, 333.5e3, 4e5] {
            let (t, e) = c.state(h);
            assert!((c.enthalpy(t, e) - h).abs() < 1e-6, "{h}");
        }
        // All water: sensible heat with the water's capacity.
        let w = MeltCell {
            ice: 0.0,
            water: 2.0,
            ..c
        };
        let (t, e) = w.state(4186.0);
        assert!((t - 273.65).abs() < 1e-12 && e == 0.0);
        assert!((w.enthalpy(272.15, 0.0) + 8372.0).abs() < 1e-9);
    }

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
