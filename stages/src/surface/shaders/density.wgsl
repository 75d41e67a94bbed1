// DensityField on the device (stages/src/surface/density_field/): Eq. 4 at each sampled grid
// corner, Phi = sqrt(sum [f(X_a) (1 - r / h)]^2) over the ice particles of the lattice cells
// within h, in the CPU's loop order.
struct Params {
    lorigin: vec3<f32>, lspacing: f32, // ice lattice
    ldims: vec3<u32>, m: u32,          // lattice cells per axis, corners
    gorigin: vec3<f32>, gs: f32,       // sample grid origin and spacing, m
    h: f32, pad0: u32, pad1: u32, pad2: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> corners: array<i32>;   // 3 per corner
@group(0) @binding(2) var<storage, read> pos: array<f32>;       // 3 per particle
@group(0) @binding(3) var<storage, read> weights: array<f32>;   // f(X) per particle
@group(0) @binding(4) var<storage, read> lattice: array<u32>;
@group(0) @binding(5) var<storage, read_write> values: array<f32>;

fn lcell(x: vec3<f32>) -> vec3<i32> {
    return vec3<i32>(floor((x - P.lorigin) / P.lspacing));
}

@compute @workgroup_size(64)
fn phi(@builtin(global_invocation_id) id: vec3<u32>) {
    let q = id.x;
    if (q >= P.m) {
        return;
    }
    let g = vec3<f32>(f32(corners[3u * q]), f32(corners[3u * q + 1u]), f32(corners[3u * q + 2u]));
    let x = P.gorigin + g * P.gs;
    let lo = lcell(x - vec3<f32>(P.h));
    let hi = lcell(x + vec3<f32>(P.h));
    var s = 0.0;
    for (var k = lo.z; k <= hi.z; k++) {
        for (var j = lo.y; j <= hi.y; j++) {
            for (var i = lo.x; i <= hi.x; i++) {
                let a = occupant(vec3<i32>(i, j, k), P.ldims);
                if (a == NONE) {
                    continue;
                }
                let c = vec3<f32>(pos[3u * a], pos[3u * a + 1u], pos[3u * a + 2u]);
                let r = distance(x, c);
                if (r < P.h) {
                    let t = weights[a] * (1.0 - r / P.h);
                    s += t * t;
                }
            }
        }
    }
    values[q] = sqrt(s);
}
