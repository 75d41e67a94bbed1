// Conduction on the device (stages/src/heat/conduction/): the lattice heat equation with
// harmonic-mean conductivities and the pair-flux clip. `links` builds each particle's links
// (neighbours, conductances, capacities) once per step and the stability limit; `step` is one
// internal substep, reading one set of (T hi, T lo, E) buffers and writing the other
// (ping-pong), so every particle sees its neighbours' start-of-substep state as on the CPU.
struct Params {
    h: f32,          // internal substep, s (0 for the stability pass)
    dx: f32,         // lattice spacing, m
    v_init: f32,     // voxel volume, m^3
    n: u32,          // particles
    dims: vec3<u32>, // lattice cells per axis
    pad: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> mass: array<f32>;
@group(0) @binding(2) var<storage, read> object: array<u32>;
@group(0) @binding(3) var<storage, read> phase: array<u32>;
@group(0) @binding(4) var<storage, read> ice_volume: array<f32>;
@group(0) @binding(5) var<storage, read> ice_volume_lo: array<f32>;
@group(0) @binding(6) var<storage, read> t_in: array<f32>;
@group(0) @binding(7) var<storage, read> tlo_in: array<f32>;
@group(0) @binding(8) var<storage, read> e_in: array<f32>;
@group(0) @binding(9) var<storage, read_write> t_out: array<f32>;
@group(0) @binding(10) var<storage, read_write> tlo_out: array<f32>;
@group(0) @binding(11) var<storage, read_write> e_out: array<f32>;
@group(0) @binding(12) var<storage, read> materials: array<vec4<f32>>; // c, T_m, k, -
@group(0) @binding(13) var<storage, read> cells: array<u32>;
@group(0) @binding(14) var<storage, read> lattice: array<u32>;
// min C / sum G, min T, max T (f32 bits: positive floats order as their bits)
@group(0) @binding(15) var<storage, read_write> ratio: array<atomic<u32>, 3>;
@group(0) @binding(16) var<storage, read_write> links: array<Link>;

// A particle's links: neighbours (NONE past n), conductances G (W/K), capacity C = m c (J/K),
// C / n, and its melting point.
struct Link {
    to: array<u32, 6>,
    g: array<f32, 6>,
    cap: f32,
    cap_per_link: f32,
    tm: f32,
    n: u32,
}

const FACES = array<vec3<i32>, 6>(
    vec3<i32>(1, 0, 0), vec3<i32>(-1, 0, 0), vec3<i32>(0, 1, 0),
    vec3<i32>(0, -1, 0), vec3<i32>(0, 0, 1), vec3<i32>(0, 0, -1),
);

// Contact-area factor (V / V_init)^(2/3).
fn area(p: u32) -> f32 {
    let v = (ice_volume[p] + ice_volume_lo[p]) / P.v_init;
    if (v <= 0.0) {
        return 0.0;
    }
    return pow(v, 2.0 / 3.0);
}

fn capacity(p: u32) -> f32 {
    return mass[p] * materials[object[p]].x;
}

// Ice face neighbour of ice particle a across face d, or NONE.
fn neighbour(a: u32, d: u32) -> u32 {
    if (phase[a] != 0u || cells[a] == NONE) {
        return NONE;
    }
    let q = occupant(cell_coords(cells[a], P.dims) + FACES[d], P.dims);
    if (q == NONE || phase[q] != 0u) {
        return NONE;
    }
    return q;
}

// Conductance G_ab = k_ab dx min(area), W/K.
fn conductance(a: u32, b: u32) -> f32 {
    let ka = materials[object[a]].z;
    let kb = materials[object[b]].z;
    var kh = 0.0;
    if (ka + kb > 0.0) {
        kh = 2.0 * ka * kb / (ka + kb);
    }
    return kh * P.dx * min(area(a), area(b));
}


// Links of every particle, the explicit stability limit (min over particles holding a tenth
// of their ice of C / sum G) and the temperature range; atomic min / max on the bits of
// positive floats are exact and independent of the order.
@compute @workgroup_size(64)
fn build_links(@builtin(global_invocation_id) id: vec3<u32>) {
    let a = id.x;
    if (a >= P.n) {
        return;
    }
    var l: Link;
    l.n = 0u;
    var sum = 0.0;
    for (var d = 0u; d < 6u; d++) {
        l.to[d] = NONE;
        l.g[d] = 0.0;
        let b = neighbour(a, d);
        if (b != NONE) {
            let g = conductance(a, b);
            if (g > 0.0) {
                l.to[l.n] = b;
                l.g[l.n] = g;
                l.n++;
                sum += g;
            }
        }
    }
    l.cap = capacity(a);
    l.cap_per_link = 0.0;
    if (l.n > 0u) {
        l.cap_per_link = l.cap / f32(l.n);
    }
    l.tm = materials[object[a]].y;
    links[a] = l;
    if (sum > 0.0 && area(a) > pow(0.1, 2.0 / 3.0)) {
        atomicMin(&ratio[0], bitcast<u32>(l.cap / sum));
    }
    // A uniform temperature (the CPU path's skip) needs no substeps.
    atomicMin(&ratio[1], bitcast<u32>(t_in[a]));
    atomicMax(&ratio[2], bitcast<u32>(t_in[a]));
}

// One internal substep.
@compute @workgroup_size(64)
fn step(@builtin(global_invocation_id) id: vec3<u32>) {
    let a = id.x;
    if (a >= P.n) {
        return;
    }
    var tt = vec2<f32>(t_in[a], tlo_in[a]);
    var ee = e_in[a];
    let l = links[a];
    if (l.n > 0u) {
        var q = 0.0;
        for (var i = 0u; i < l.n; i++) {
            let b = l.to[i];
            let dtemp = (t_in[b] - tt.x) + (tlo_in[b] - tt.y);
            let clip = abs(dtemp) * min(l.cap_per_link, links[b].cap_per_link);
            q += clamp(l.g[i] * P.h * dtemp, -clip, clip);
        }
        let r = deposit(q, l.cap, l.tm, tt, ee);
        tt = r.xy;
        ee = r.z;
    }
    t_out[a] = tt.x;
    tlo_out[a] = tt.y;
    e_out[a] = ee;
}

// Copies the in set to the out set (after an odd number of substeps).
@compute @workgroup_size(64)
fn copy_back(@builtin(global_invocation_id) id: vec3<u32>) {
    let a = id.x;
    if (a >= P.n) {
        return;
    }
    t_out[a] = t_in[a];
    tlo_out[a] = tlo_in[a];
    e_out[a] = e_in[a];
}
