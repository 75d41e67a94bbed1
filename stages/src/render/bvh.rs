//! A linear BVH [LGS*09]: primitives sorted along a 30-bit Morton curve of their box centres,
//! the hierarchy split where the highest bit of the codes changes (a binary radix tree), then
//! boxes fitted bottom-up. Built in O(n log n) with a parallel sort; traversed front to back.

use icemelt_framework::glam::{Vec3, Vec3A};
use rayon::prelude::*;

/// An axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Lowest corner.
    pub min: Vec3,
    /// Highest corner.
    pub max: Vec3,
}

impl Aabb {
    /// The empty box.
    pub const EMPTY: Aabb = Aabb {
        min: Vec3::splat(f32::INFINITY),
        max: Vec3::splat(f32::NEG_INFINITY),
    };

    /// The smallest box holding both.
    pub fn union(self, o: Aabb) -> Aabb {
        Aabb {
            min: self.min.min(o.min),
            max: self.max.max(o.max),
        }
    }

    /// Centre.
    pub fn centre(&self) -> Vec3 {
        0.5 * (self.min + self.max)
    }

    /// Entry and exit ray parameters of the ray `o + t d` (with `inv = 1 / d`) within
    /// `[t0, t1]`, if it meets the box.
    #[inline]
    pub fn hit(&self, o: Vec3, inv: Vec3, t0: f32, t1: f32) -> Option<f32> {
        let a = (self.min - o) * inv;
        let b = (self.max - o) * inv;
        let near = a.min(b).max_element().max(t0);
        let far = a.max(b).min_element().min(t1);
        (near <= far).then_some(near)
    }
}

/// Spreads the low 10 bits of `v` to every third bit.
fn spread(mut v: u32) -> u32 {
    v &= 0x3ff;
    v = (v | (v << 16)) & 0x030000ff;
    v = (v | (v << 8)) & 0x0300f00f;
    v = (v | (v << 4)) & 0x030c30c3;
    v = (v | (v << 2)) & 0x09249249;
    v
}

/// 30-bit Morton code of a point with coordinates in [0, 1].
pub fn morton(p: Vec3) -> u32 {
    let q = (p.clamp(Vec3::ZERO, Vec3::ONE) * 1023.0).as_uvec3();
    spread(q.x) | (spread(q.y) << 1) | (spread(q.z) << 2)
}

/// A box in 4-lane vectors (the traversal's box test in SIMD; the same arithmetic per lane).
#[derive(Clone, Copy, Debug)]
struct Bounds {
    min: Vec3A,
    max: Vec3A,
}

impl Bounds {
    /// [`Aabb::hit`] for this box.
    #[inline]
    fn hit(&self, o: Vec3A, inv: Vec3A, t0: f32, t1: f32) -> Option<f32> {
        let a = (self.min - o) * inv;
        let b = (self.max - o) * inv;
        let near = a.min(b).max_element().max(t0);
        let far = a.max(b).min_element().min(t1);
        (near <= far).then_some(near)
    }
}

impl From<Aabb> for Bounds {
    fn from(b: Aabb) -> Bounds {
        Bounds {
            min: b.min.into(),
            max: b.max.into(),
        }
    }
}

/// A node: a box and either two children or a run of primitives.
#[derive(Clone, Copy, Debug)]
struct Node {
    bounds: Bounds,
    /// Internal: the children's node indices.
    left: u32,
    right: u32,
    /// Leaf: first index into the sorted primitive order and the count (0 for internal).
    first: u32,
    count: u32,
}

/// The hierarchy over a set of boxes.
#[derive(Clone, Debug, Default)]
pub struct Bvh {
    nodes: Vec<Node>,
    /// Primitive indices in Morton order.
    order: Vec<u32>,
}

/// Most primitives in a leaf.
const LEAF: usize = 4;

impl Bvh {
    /// Builds the LBVH over `boxes` (one per primitive).
    pub fn build(boxes: &[Aabb]) -> Bvh {
        if boxes.is_empty() {
            return Bvh::default();
        }
        let scene = boxes.iter().fold(Aabb::EMPTY, |a, b| a.union(*b));
        let size = (scene.max - scene.min).max(Vec3::splat(1e-12));
        let mut keyed: Vec<(u32, u32)> = boxes
            .par_iter()
            .enumerate()
            .map(|(i, b)| (morton((b.centre() - scene.min) / size), i as u32))
            .collect();
        keyed.par_sort_unstable();
        let codes: Vec<u32> = keyed.iter().map(|k| k.0).collect();
        let order: Vec<u32> = keyed.iter().map(|k| k.1).collect();
        let mut bvh = Bvh {
            nodes: Vec::with_capacity(2 * boxes.len() / LEAF + 1),
            order,
        };
        bvh.split(&codes, boxes, 0, boxes.len());
        bvh
    }

    /// Builds the subtree over sorted primitives `[lo, hi)`; returns its node index.
    fn split(&mut self, codes: &[u32], boxes: &[Aabb], lo: usize, hi: usize) -> u32 {
        let id = self.nodes.len() as u32;
        self.nodes.push(Node {
            bounds: Aabb::EMPTY.into(),
            left: 0,
            right: 0,
            first: lo as u32,
            count: (hi - lo) as u32,
        });
        if hi - lo <= LEAF {
            let b = self.order[lo..hi]
                .iter()
                .fold(Aabb::EMPTY, |a, &i| a.union(boxes[i as usize]));
            self.nodes[id as usize].bounds = b.into();
            return id;
        }
        // Split where the highest differing bit of the range's codes flips (mid if all equal).
        let (a, b) = (codes[lo], codes[hi - 1]);
        let mid = if a == b {
            (lo + hi) / 2
        } else {
            let bit = 31 - (a ^ b).leading_zeros();
            let prefix = a >> bit;
            lo + codes[lo..hi].partition_point(|&c| c >> bit == prefix)
        };
        let l = self.split(codes, boxes, lo, mid);
        let r = self.split(codes, boxes, mid, hi);
        let (bl, br) = (self.nodes[l as usize].bounds, self.nodes[r as usize].bounds);
        let bounds = Bounds {
            min: bl.min.min(br.min),
            max: bl.max.max(br.max),
        };
        let n = &mut self.nodes[id as usize];
        (n.left, n.right, n.count, n.bounds) = (l, r, 0, bounds);
        id
    }

    /// Visits the primitives whose boxes the ray `o + t d`, `t` in `[t0, t_max]`, meets, nearer
    /// boxes first. `visit(primitive, t_max)` returns a new, smaller `t_max` when it found a
    /// hit (boxes beyond it are then skipped), or `None`.
    pub fn traverse(
        &self,
        o: Vec3,
        d: Vec3,
        t0: f32,
        mut t_max: f32,
        mut visit: impl FnMut(u32, f32) -> Option<f32>,
    ) {
        if self.nodes.is_empty() {
            return;
        }
        let (o, inv) = (Vec3A::from(o), Vec3A::from(d.recip()));
        // A fixed stack (no allocation per ray) of nodes and the ray parameter where the ray
        // enters their boxes: the depth of a Morton-split tree is at most 31 levels of code
        // bits plus the equal-code halvings, far below 128. A node popped once `t_max` has
        // fallen below its entry is skipped without reading it (the test of its box against
        // the smaller `t_max` would fail).
        let mut stack = [(0u32, 0.0f32); 128];
        let mut top = 0usize;
        let push = |stack: &mut [(u32, f32); 128], top: &mut usize, i: u32, t: f32| {
            stack[*top] = (i, t);
            *top += 1;
        };
        match self.nodes[0].bounds.hit(o, inv, t0, t_max) {
            Some(t) => push(&mut stack, &mut top, 0, t),
            None => return,
        }
        while top > 0 {
            top -= 1;
            let (i, entry) = stack[top];
            if entry > t_max {
                continue;
            }
            let n = self.nodes[i as usize];
            if n.count > 0 {
                for &p in &self.order[n.first as usize..(n.first + n.count) as usize] {
                    if let Some(t) = visit(p, t_max) {
                        t_max = t_max.min(t);
                    }
                }
                continue;
            }
            let (l, r) = (self.nodes[n.left as usize], self.nodes[n.right as usize]);
            let (tl, tr) = (
                l.bounds.hit(o, inv, t0, t_max),
                r.bounds.hit(o, inv, t0, t_max),
            );
            match (tl, tr) {
                (Some(a), Some(b)) => {
                    // Push the farther first so the nearer is visited first.
                    if a <= b {
                        push(&mut stack, &mut top, n.right, b);
                        push(&mut stack, &mut top, n.left, a);
                    } else {
                        push(&mut stack, &mut top, n.left, a);
                        push(&mut stack, &mut top, n.right, b);
                    }
                }
                (Some(a), None) => push(&mut stack, &mut top, n.left, a),
                (None, Some(b)) => push(&mut stack, &mut top, n.right, b),
                (None, None) => {}
            }
        }
    }

    /// Number of nodes.
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }
}

/// Ray-triangle intersection (Moller-Trumbore): the ray parameter in `(t0, t1)`, if any.
#[inline]
pub fn hit_triangle(o: Vec3, d: Vec3, a: Vec3, b: Vec3, c: Vec3, t0: f32, t1: f32) -> Option<f32> {
    let (e1, e2) = (b - a, c - a);
    let p = d.cross(e2);
    let det = e1.dot(p);
    if det.abs() < 1e-20 {
        return None;
    }
    let inv = 1.0 / det;
    let s = o - a;
    let u = s.dot(p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = s.cross(e1);
    let v = d.dot(q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let t = e2.dot(q) * inv;
    (t > t0 && t < t1).then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_interleaves_the_axes() {
        assert_eq!(morton(Vec3::ZERO), 0);
        assert_eq!(morton(Vec3::new(1.0, 0.0, 0.0)), 0x09249249);
        assert_eq!(morton(Vec3::new(0.0, 1.0, 0.0)), 0x09249249 << 1);
        assert_eq!(morton(Vec3::ONE), 0x3fffffff);
    }

    #[test]
    fn a_ray_through_a_triangle_hits_it_once() {
        let (a, b, c) = (Vec3::ZERO, Vec3::X, Vec3::Y);
        let o = Vec3::new(0.25, 0.25, 1.0);
        assert!((hit_triangle(o, -Vec3::Z, a, b, c, 0.0, 10.0).unwrap() - 1.0).abs() < 1e-6);
        assert!(hit_triangle(o, Vec3::Z, a, b, c, 0.0, 10.0).is_none());
        assert!(hit_triangle(Vec3::new(0.8, 0.8, 1.0), -Vec3::Z, a, b, c, 0.0, 10.0).is_none());
    }
}
