// Helpers shared by the icemelt kernels (prepended to each kernel's source). A kernel that
// uses the lattice helpers declares `lattice: array<u32>` (the bricked map of lattice.wgsl,
// appended with this file); WGSL resolves module-scope names in any order.

const NONE: u32 = 0xffffffffu;

// A zero the compiler cannot see (binding 63, bound by every kernel that uses pair_add): the
// sums below must be rounded as written, and an optimiser that treats f32 sums as exact
// (lavapipe's does) folds the error term of a plain two-sum to 0 and loses the low bits.
@group(0) @binding(63) var<uniform> OPAQUE: vec4<u32>;

fn rounded(v: f32) -> f32 {
    return select(v, 0.0, OPAQUE.x != 0u);
}

// (hi, lo) + x as a renormalised pair (Fast2Sum, |x| <= |hi|): the low bits an f32 would
// drop are kept, as the compensated columns on the CPU do (stages/src/support/compensated.rs).
fn pair_add(p: vec2<f32>, x: f32) -> vec2<f32> {
    var a = p.x;
    var b = x;
    if (abs(b) > abs(a)) {
        a = x;
        b = p.x;
    }
    let s = rounded(a + b);
    let lo = p.y + (b - (s - a));
    let h = rounded(s + lo);
    return vec2<f32>(h, lo - (h - s));
}

// Heat dq (J) into a particle of heat capacity mc (J/K) and melting point tm (K): sensible
// heat below tm, latent heat e (J) at it; heat removed takes latent heat back first
// (stages/src/heat/latent.rs::deposit_f64). Returns (T hi, T lo, e).
fn deposit(dq: f32, mc: f32, tm: f32, t: vec2<f32>, e: f32) -> vec3<f32> {
    var tt = t;
    var ee = e;
    let below = (tm - tt.x) - tt.y;
    if (dq >= 0.0) {
        var room = 0.0;
        if (below > 0.0) {
            room = mc * below;
        }
        if (dq <= room) {
            tt = pair_add(tt, dq / mc);
        } else {
            if (below > 0.0) {
                tt = vec2<f32>(tm, 0.0);
            }
            ee = ee + (dq - room);
        }
    } else {
        let take = min(-dq, ee);
        ee = ee - take;
        let rest = -dq - take;
        if (rest > 0.0 && mc > 0.0) {
            tt = pair_add(tt, -rest / mc);
        }
    }
    return vec3<f32>(tt.x, tt.y, ee);
}

// (i, j, k) of a linear cell on a lattice of `dims` cells.
fn cell_coords(l: u32, dims: vec3<u32>) -> vec3<i32> {
    return vec3<i32>(i32(l % dims.x), i32((l / dims.x) % dims.y), i32(l / (dims.x * dims.y)));
}

// The particle in cell c, or NONE (also outside the lattice).
fn occupant(c: vec3<i32>, dims: vec3<u32>) -> u32 {
    if (any(c < vec3<i32>(0)) || any(vec3<u32>(c) >= dims)) {
        return NONE;
    }
    return lattice_word(vec3<u32>(c), dims);
}
