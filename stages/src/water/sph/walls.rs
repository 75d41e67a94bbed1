//! The collisions of the water with floors, tables, ceilings, the ice voxels and the domain walls.

use icemelt_framework::glam::Vec3;
use icemelt_framework::lattice::FACES;
use icemelt_framework::scene::Facing;

/// What a water particle collides with: floors, tables and ceilings, the ice voxels and the
/// domain walls.
pub(crate) struct Walls<'a> {
    pub(crate) planes: &'a [icemelt_framework::scene::Plane],
    pub(crate) lattice: &'a icemelt_framework::lattice::Lattice,
    /// Lowest corner of the domain, m.
    pub(crate) lo: Vec3,
    /// Highest corner of the domain, m.
    pub(crate) hi: Vec3,
    /// Particle radius, m.
    pub(crate) radius: f32,
    /// Fraction of the normal velocity kept.
    pub(crate) restitution: f32,
}

impl Walls<'_> {
    /// A particle moving from `x0` to `xi` with velocity `vi`, after the collisions: the
    /// corrected position and velocity.
    pub(crate) fn collide(&self, x0: Vec3, mut xi: Vec3, mut vi: Vec3) -> (Vec3, Vec3) {
        let (radius, lat, e) = (self.radius, self.lattice, self.restitution);
        for p in self.planes {
            let inside = p
                .rect
                .is_none_or(|(a, b)| xi.x >= a.x && xi.x <= b.x && xi.z >= a.y && xi.z <= b.y);
            if !inside {
                continue;
            }
            match p.facing {
                Facing::Up if x0.y >= p.height - radius && xi.y < p.height + radius => {
                    xi.y = p.height + radius;
                    vi.y = -e * vi.y.min(0.0);
                }
                Facing::Down if x0.y <= p.height + radius && xi.y > p.height - radius => {
                    xi.y = p.height - radius;
                    vi.y = -e * vi.y.max(0.0);
                }
                _ => {}
            }
        }
        // Ice voxels: a particle that ends inside one leaves through its nearest open face.
        let c = lat.cell_of_point(xi);
        if lat.occupied(c) {
            let local = (xi - lat.centre(c)) / lat.spacing;
            let mut best: Option<(f32, icemelt_framework::glam::IVec3)> = None;
            for d in FACES {
                if lat.occupied(c + d) {
                    continue;
                }
                let depth = 0.5 - local.dot(d.as_vec3());
                if best.is_none_or(|(b, _)| depth < b) {
                    best = Some((depth, d));
                }
            }
            if let Some((depth, d)) = best {
                let n = d.as_vec3();
                xi += n * (depth * lat.spacing + 1e-4 * lat.spacing);
                let vn = vi.dot(n);
                if vn < 0.0 {
                    vi -= (1.0 + e) * vn * n;
                }
            }
        }
        for k in 0..3 {
            if xi[k] < self.lo[k] + radius {
                xi[k] = self.lo[k] + radius;
                vi[k] = -e * vi[k].min(0.0);
            } else if xi[k] > self.hi[k] - radius {
                xi[k] = self.hi[k] - radius;
                vi[k] = -e * vi[k].max(0.0);
            }
        }
        (xi, vi)
    }
}
