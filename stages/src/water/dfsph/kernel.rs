//! The cubic spline kernel of the divergence-free solver (Bender & Koschier's choice): its value and
//! gradient with support `h`.

use icemelt_framework::glam::Vec3;

/// The cubic spline kernel of support radius `h` (zero from `r = h` on).
#[derive(Clone, Copy, Debug)]
pub struct Cubic {
    pub(super) h: f32,
    pub(super) k: f32,
}

impl Cubic {
    /// The kernel of support radius `h`, m.
    pub fn new(h: f32) -> Self {
        Cubic {
            h,
            k: 8.0 / (std::f32::consts::PI * h * h * h),
        }
    }

    /// W(r), 1/m^3.
    #[inline]
    pub fn w(&self, r: f32) -> f32 {
        let q = r / self.h;
        if q <= 0.5 {
            self.k * (6.0 * q * q * (q - 1.0) + 1.0)
        } else if q <= 1.0 {
            let a = 1.0 - q;
            self.k * 2.0 * a * a * a
        } else {
            0.0
        }
    }

    /// `(W(r), grad W(x))` at offset `x` of length `r` (`r = |x|`, given), as [`Cubic::w`]
    /// and [`Cubic::grad`] compute them (bit for bit), with one square root and one branch.
    #[inline]
    pub fn w_grad(&self, x: Vec3, r: f32) -> (f32, Vec3) {
        let q = r / self.h;
        if q > 1.0 {
            return (0.0, Vec3::ZERO);
        }
        let (w, dw) = if q <= 0.5 {
            (
                self.k * (6.0 * q * q * (q - 1.0) + 1.0),
                self.k * (18.0 * q * q - 12.0 * q) / self.h,
            )
        } else {
            let a = 1.0 - q;
            (self.k * 2.0 * a * a * a, -6.0 * self.k * a * a / self.h)
        };
        if r < 1e-9 * self.h {
            return (w, Vec3::ZERO);
        }
        (w, x * (dw / r))
    }

    /// grad W at offset `x` (from the neighbour to the particle), 1/m^4.
    #[inline]
    pub fn grad(&self, x: Vec3) -> Vec3 {
        let r = x.length();
        let q = r / self.h;
        if r < 1e-9 * self.h || q > 1.0 {
            return Vec3::ZERO;
        }
        let dw = if q <= 0.5 {
            self.k * (18.0 * q * q - 12.0 * q) / self.h
        } else {
            let a = 1.0 - q;
            -6.0 * self.k * a * a / self.h
        };
        x * (dw / r)
    }
}
