// The divergence-free solver of SphFluid on the device (stages/src/water/dfsph/, the CPU twin;
// host side in stages/src/water/dfsph/device.rs): the same substep over the water particles,
// gathered into compact arrays. Neighbours are found afresh in each pass from two grids of
// cells of the support radius: the fluid's (grid.wgsl, rebuilt every substep) and the
// boundary samples' (built on the host once a step; same cells). Every sum runs over the 27
// cells in a fixed order and within a cell in ascending index, so two runs are identical.
// The solves' mean and peak residuals are reduced per workgroup of 64 and then by one
// workgroup in a fixed order (`reduce_*`), which also decides whether the solve goes on:
// the iteration kernels do nothing once `state[0]` (done) is set, so the host can queue a
// batch of iterations and read the state once per batch.
struct Params {
    lo: vec3<f32>, h: f32,               // domain min (m), support radius (m)
    hi: vec3<f32>, radius: f32,          // domain max (m), collision guard radius (m)
    nw: u32, nwalls: u32, nplanes: u32, max_it: u32,
    ldims: vec3<u32>, nparts: u32,       // ice lattice cells per axis; partial sums (groups of 64)
    lorigin: vec3<f32>, lspacing: f32,
    rho0: f32, kw: f32, spacing: f32, restitution: f32, // kg/m^3, 8 / (pi h^3), m, -
    nu: f32, gamma: f32, beta: f32, xsph: f32,
    tol_density: f32, tol_divergence: f32, dt_total: f32, friction: f32, // -, -, s, 1/s
    gravity: vec3<f32>, full: f32,       // m/s^2; water particles in a full neighbourhood
}

// The CPU's film_weight: a film's weight falls from 1 to 0 between these shares of a full
// neighbourhood (FILM_FULL - FILM_SPAN and FILM_FULL).
const FILM_FULL: f32 = 0.4074074;  // 11 / 27
const FILM_SPAN: f32 = 0.11111111; // 3 / 27

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> water: array<u32>;          // store index of water k
@group(0) @binding(2) var<storage, read_write> pos: array<f32>;      // store columns
@group(0) @binding(3) var<storage, read_write> vel: array<f32>;
@group(0) @binding(4) var<storage, read> mass: array<f32>;
@group(0) @binding(5) var<storage, read> ext: array<f32>;
@group(0) @binding(6) var<storage, read_write> density: array<f32>;
@group(0) @binding(7) var<storage, read_write> age: array<f32>;
@group(0) @binding(8) var<storage, read_write> xw: array<vec4<f32>>;  // position, mass
@group(0) @binding(9) var<storage, read_write> vw: array<vec4<f32>>;  // velocity, -
@group(0) @binding(10) var<storage, read_write> aw: array<vec4<f32>>; // velocity change
@group(0) @binding(11) var<storage, read_write> ew: array<vec4<f32>>; // other acceleration
@group(0) @binding(12) var<storage, read_write> rho: array<f32>;
@group(0) @binding(13) var<storage, read_write> pressure: array<f32>; // store column
@group(0) @binding(14) var<storage, read_write> factor: array<f32>;
@group(0) @binding(15) var<storage, read_write> wgrad: array<vec4<f32>>; // walls' grad, partners
@group(0) @binding(16) var<storage, read_write> sgrad: array<vec4<f32>>; // solid's grad
@group(0) @binding(17) var<storage, read_write> maxima: array<atomic<u32>, 1>; // |v| bits
@group(0) @binding(20) var<uniform> step_dt: vec4<f32>;              // x: this substep's dt
@group(0) @binding(21) var<storage, read_write> kappa: array<f32>;   // m^2 (k dt^2)
@group(0) @binding(22) var<storage, read_write> kappa_v: array<f32>; // m^2/s (kv dt)
@group(0) @binding(23) var<storage, read_write> ksum: array<f32>;    // this solve's stiffness
@group(0) @binding(24) var<storage, read_write> kk: array<f32>;      // this iteration's
@group(0) @binding(25) var<storage, read_write> res: array<f32>;     // residual per particle
@group(0) @binding(26) var<storage, read_write> tgt: array<f32>;
@group(0) @binding(27) var<storage, read_write> vbefore: array<vec4<f32>>;
@group(0) @binding(28) var<storage, read_write> partials: array<vec4<f32>>; // sum, max, sum target
// done, iteration, capped, -, mean residual, the stats' density error, peak, -
@group(0) @binding(29) var<storage, read_write> state: array<u32, 8>;
@group(0) @binding(36) var<storage, read> bsamples: array<vec4<f32>>; // position, volume; by cell
@group(0) @binding(37) var<storage, read> bstart: array<u32>;         // ncell + 1
@group(0) @binding(38) var<storage, read> walls: array<vec4<f32>>;    // (n, offset), (lo.xz, hi.xz)
@group(0) @binding(39) var<storage, read> tables: array<vec4<f32>>;   // (phi, a, adh, -), (drag t, n, -, -)
@group(0) @binding(40) var<storage, read_write> normals: array<vec4<f32>>;
@group(0) @binding(41) var<storage, read_write> impulse: array<vec4<f32>>; // pressure, guard

const TABLE_N: u32 = 1024u;
const RELAX: f32 = 0.5;
const PEAK: f32 = 10.0;
const CORRECTION_SPEED: f32 = 0.1;
const RELAXING_KICK: f32 = 1.0;
const ADHESION_SCALE: f32 = 0.007;
const PI: f32 = 3.14159265358979;

// ---- kernels and tables (water/dfsph/: kernel.rs Cubic, boundary.rs HalfSpace, tension.rs cohesion, adhesion_shape) ----

fn cubic_w(r: f32) -> f32 {
    let q = r / P.h;
    if (q <= 0.5) {
        return P.kw * (6.0 * q * q * (q - 1.0) + 1.0);
    } else if (q <= 1.0) {
        let a = 1.0 - q;
        return P.kw * 2.0 * a * a * a;
    }
    return 0.0;
}

fn cubic_grad(d: vec3<f32>, r: f32) -> vec3<f32> {
    let q = r / P.h;
    if (q > 1.0 || r < 1e-9 * P.h) {
        return vec3<f32>(0.0);
    }
    var dw: f32;
    if (q <= 0.5) {
        dw = P.kw * (18.0 * q * q - 12.0 * q) / P.h;
    } else {
        let a = 1.0 - q;
        dw = -6.0 * P.kw * a * a / P.h;
    }
    return d * (dw / r);
}

fn cohesion(r: f32) -> f32 {
    let q = r / P.h;
    if (q <= 0.0 || q > 1.0) {
        return 0.0;
    }
    let k = 32.0 / (PI * P.h * P.h * P.h);
    let a = (1.0 - q) * q;
    let c = a * a * a;
    if (2.0 * q > 1.0) {
        return k * c;
    }
    return k * (2.0 * c - 1.0 / 64.0);
}

fn adhesion_shape(q: f32) -> f32 {
    if (q > 0.5 && q <= 1.0) {
        return sqrt(sqrt(max(-4.0 * q * q + 6.0 * q - 2.0, 0.0)));
    }
    return 0.0;
}

// (phi, a, adh) at q, linearly interpolated; nothing from q = 1 on.
fn half_at(q: f32) -> vec3<f32> {
    if (q >= 1.0) {
        return vec3<f32>(0.0);
    }
    let t = max(q, 0.0) * f32(TABLE_N);
    let i = min(u32(t), TABLE_N - 1u);
    let f = t - f32(i);
    let a = tables[2u * i].xyz;
    let b = tables[2u * (i + 1u)].xyz;
    return a + f * (b - a);
}

// The drag table at q (nearest entry below).
fn drag_at(q: f32) -> vec2<f32> {
    if (q >= 1.0) {
        return vec2<f32>(0.0);
    }
    let i = min(u32(max(q, 0.0) * f32(TABLE_N)), TABLE_N);
    return tables[2u * i + 1u].xy;
}

fn covers(k: u32, x: vec3<f32>) -> bool {
    let r = walls[2u * k + 1u];
    return x.x >= r.x && x.x <= r.z && x.z >= r.y && x.z <= r.w;
}

// The walls' share of the kernel at x and its gradient (Boundary::wall_terms): the union of
// the half spaces as 1 - prod (1 - phi_k).
fn wall_terms(x: vec3<f32>) -> vec4<f32> {
    var phis: array<f32, 8>;
    var grads: array<vec3<f32>, 8>;
    var n = 0u;
    for (var k = 0u; k < P.nwalls; k++) {
        if (!covers(k, x)) {
            continue;
        }
        let w = walls[2u * k];
        let t = half_at((dot(w.xyz, x) - w.w) / P.h);
        if (t.x > 0.0 && n < 8u) {
            phis[n] = t.x;
            grads[n] = -w.xyz * (t.y / P.h);
            n++;
        }
    }
    var keep = 1.0;
    for (var k = 0u; k < n; k++) {
        keep *= 1.0 - phis[k];
    }
    var g = vec3<f32>(0.0);
    for (var k = 0u; k < n; k++) {
        var others = 1.0;
        for (var l = 0u; l < n; l++) {
            if (l != k) {
                others *= 1.0 - phis[l];
            }
        }
        g += grads[k] * others;
    }
    return vec4<f32>(g, 1.0 - keep);
}

fn wall_drag(x: vec3<f32>, v: vec3<f32>) -> vec3<f32> {
    var a = vec3<f32>(0.0);
    for (var k = 0u; k < P.nwalls; k++) {
        if (!covers(k, x)) {
            continue;
        }
        let w = walls[2u * k];
        let d = drag_at((dot(w.xyz, x) - w.w) / P.h);
        let vn = w.xyz * dot(w.xyz, v);
        a += ((v - vn) * d.x + vn * d.y) / (P.h * P.h);
    }
    return a;
}

fn wall_adhesion(x: vec3<f32>) -> vec3<f32> {
    var a = vec3<f32>(0.0);
    for (var k = 0u; k < P.nwalls; k++) {
        if (!covers(k, x)) {
            continue;
        }
        let w = walls[2u * k];
        a -= w.xyz * (ADHESION_SCALE * half_at((dot(w.xyz, x) - w.w) / P.h).z);
    }
    return a;
}

fn done() -> bool {
    return state[0] != 0u;
}

// ---- step set-up ----

@compute @workgroup_size(64)
fn gather(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    let i = water[k];
    xw[k] = vec4<f32>(pos[3u * i], pos[3u * i + 1u], pos[3u * i + 2u], mass[i]);
    vw[k] = vec4<f32>(vel[3u * i], vel[3u * i + 1u], vel[3u * i + 2u], 0.0);
    ew[k] = vec4<f32>(vec3<f32>(ext[3u * i], ext[3u * i + 1u], ext[3u * i + 2u]) + P.gravity, 0.0);
    kappa[k] = 0.0;
    kappa_v[k] = 0.0;
    impulse[2u * k] = vec4<f32>(0.0);
    impulse[2u * k + 1u] = vec4<f32>(0.0);
}

@compute @workgroup_size(64)
fn clear_maxima(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x == 0u) {
        atomicStore(&maxima[0], 0u);
    }
}

@compute @workgroup_size(64)
fn speed_max(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    atomicMax(&maxima[0], bitcast<u32>(length(vw[k].xyz)));
}

// ---- 1. densities and factors ----

@compute @workgroup_size(64)
fn df_densities(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let x = xw[i].xyz;
    let c = gcoords(x);
    let h2 = P.h * P.h;
    var r = xw[i].w * cubic_w(0.0);
    var g = vec3<f32>(0.0);
    var sq = 0.0;
    var solid = vec3<f32>(0.0);
    var partners = 0u;
    for (var dz = -1; dz <= 1; dz++) {
        for (var dy = -1; dy <= 1; dy++) {
            for (var dx = -1; dx <= 1; dx++) {
                let q = c + vec3<i32>(dx, dy, dz);
                if (!gvalid(q)) {
                    continue;
                }
                let cell = gkey(q);
                for (var m = gstart[cell]; m < gstart[cell + 1u]; m++) {
                    let j = gsorted[m];
                    let d = x - xw[j].xyz;
                    let r2 = dot(d, d);
                    if (j == i || r2 >= h2) {
                        continue;
                    }
                    let rr = sqrt(r2);
                    r += xw[j].w * cubic_w(rr);
                    let t = cubic_grad(d, rr) * (xw[j].w / P.rho0);
                    g += t;
                    sq += dot(t, t);
                    partners++;
                }
                for (var m = bstart[cell]; m < bstart[cell + 1u]; m++) {
                    let b = bsamples[m];
                    let d = x - b.xyz;
                    let r2 = dot(d, d);
                    if (r2 >= h2) {
                        continue;
                    }
                    let rr = sqrt(r2);
                    r += P.rho0 * b.w * cubic_w(rr);
                    let t = cubic_grad(d, rr) * b.w;
                    g += t;
                    solid += t;
                    partners++;
                }
            }
        }
    }
    let wt = wall_terms(x);
    r += P.rho0 * wt.w;
    g += wt.xyz;
    solid += wt.xyz;
    rho[i] = r;
    let denom = dot(g, g) + sq;
    factor[i] = select(0.0, 1.0 / denom, denom > 1e-6);
    wgrad[i] = vec4<f32>(wt.xyz, f32(partners));
    sgrad[i] = vec4<f32>(solid, 0.0);
}

// The relative density change rate of particle i at the present velocities (water/dfsph/solver.rs `rate`).
fn rate(i: u32) -> f32 {
    let x = xw[i].xyz;
    let v = vw[i].xyz;
    let c = gcoords(x);
    let h2 = P.h * P.h;
    var d = 0.0;
    var db = 0.0;
    for (var dz = -1; dz <= 1; dz++) {
        for (var dy = -1; dy <= 1; dy++) {
            for (var dx = -1; dx <= 1; dx++) {
                let q = c + vec3<i32>(dx, dy, dz);
                if (!gvalid(q)) {
                    continue;
                }
                let cell = gkey(q);
                for (var m = gstart[cell]; m < gstart[cell + 1u]; m++) {
                    let j = gsorted[m];
                    let e = x - xw[j].xyz;
                    let r2 = dot(e, e);
                    if (j == i || r2 >= h2) {
                        continue;
                    }
                    d += xw[j].w / P.rho0 * dot(v - vw[j].xyz, cubic_grad(e, sqrt(r2)));
                }
                for (var m = bstart[cell]; m < bstart[cell + 1u]; m++) {
                    let b = bsamples[m];
                    let e = x - b.xyz;
                    let r2 = dot(e, e);
                    if (r2 >= h2) {
                        continue;
                    }
                    db += b.w * dot(v, cubic_grad(e, sqrt(r2)));
                }
            }
        }
    }
    return d + db + dot(v, wgrad[i].xyz);
}

var<workgroup> wsum: array<f32, 64>;
var<workgroup> wmax: array<f32, 64>;
var<workgroup> wtgt: array<f32, 64>;

// The workgroup's sum and max of `s` / `t` into partials[group] (a fixed tree: the same on
// every run).
fn write_partial(li: u32, group: u32, s: f32, mx: f32, t: f32) {
    wsum[li] = s;
    wmax[li] = mx;
    wtgt[li] = t;
    workgroupBarrier();
    for (var w = 32u; w > 0u; w >>= 1u) {
        if (li < w) {
            wsum[li] += wsum[li + w];
            wmax[li] = max(wmax[li], wmax[li + w]);
            wtgt[li] += wtgt[li + w];
        }
        workgroupBarrier();
    }
    if (li == 0u) {
        partials[group] = vec4<f32>(wsum[0], wmax[0], wtgt[0], 0.0);
    }
}

// ---- 2. divergence solve ----

@compute @workgroup_size(64)
fn div_rate(@builtin(global_invocation_id) id: vec3<u32>,
            @builtin(local_invocation_index) li: u32,
            @builtin(workgroup_id) wg: vec3<u32>) {
    // (No early return: the workgroup's barriers need every invocation.)
    let i = id.x;
    var d = 0.0;
    if (!done() && i < P.nw) {
        // Too few neighbours (a drop, a thin film): no divergence to correct.
        let w = wgrad[i];
        if (!(w.w < 20.0 && all(w.xyz == vec3<f32>(0.0)))) {
            d = max(rate(i), 0.0);
        }
        res[i] = d;
    }
    write_partial(li, wg.x, d, d, 0.0);
}

@compute @workgroup_size(64)
fn div_warm(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let dt = step_dt.x;
    var k = 0.0;
    if (res[i] > 0.0) {
        k = 0.5 * min(kappa_v[i], 0.5) / dt;
    }
    ksum[i] = k;
    kk[i] = k;
}

@compute @workgroup_size(64)
fn set_k_div(@builtin(global_invocation_id) id: vec3<u32>) {
    if (done()) {
        return;
    }
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let k = RELAX * res[i] * factor[i] / step_dt.x;
    kk[i] = k;
    ksum[i] += k;
}

// One Jacobi update of the velocities by the stiffnesses kk (water/dfsph/solver.rs `apply`).
@compute @workgroup_size(64)
fn apply(@builtin(global_invocation_id) id: vec3<u32>) {
    if (done()) {
        return;
    }
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let x = xw[i].xyz;
    let ki = kk[i];
    let c = gcoords(x);
    let h2 = P.h * P.h;
    var a = vec3<f32>(0.0);
    var ab = vec3<f32>(0.0);
    for (var dz = -1; dz <= 1; dz++) {
        for (var dy = -1; dy <= 1; dy++) {
            for (var dx = -1; dx <= 1; dx++) {
                let q = c + vec3<i32>(dx, dy, dz);
                if (!gvalid(q)) {
                    continue;
                }
                let cell = gkey(q);
                for (var m = gstart[cell]; m < gstart[cell + 1u]; m++) {
                    let j = gsorted[m];
                    let e = x - xw[j].xyz;
                    let r2 = dot(e, e);
                    if (j == i || r2 >= h2) {
                        continue;
                    }
                    a += cubic_grad(e, sqrt(r2)) * (xw[j].w / P.rho0 * (ki + kk[j]));
                }
                for (var m = bstart[cell]; m < bstart[cell + 1u]; m++) {
                    let b = bsamples[m];
                    let e = x - b.xyz;
                    let r2 = dot(e, e);
                    if (r2 >= h2) {
                        continue;
                    }
                    ab += cubic_grad(e, sqrt(r2)) * (b.w * ki);
                }
            }
        }
    }
    a += ab + wgrad[i].xyz * ki;
    vw[i] = vec4<f32>(vw[i].xyz - step_dt.x * a, 0.0);
}

// The partial sums reduced in a fixed order: each of 64 invocations adds a contiguous run,
// then a tree.
fn reduce_all(li: u32) -> vec3<f32> {
    let per = (P.nparts + 63u) / 64u;
    let a = min(li * per, P.nparts);
    let b = min(a + per, P.nparts);
    var s = 0.0;
    var mx = 0.0;
    var t = 0.0;
    for (var k = a; k < b; k++) {
        let p = partials[k];
        s += p.x;
        mx = max(mx, p.y);
        t += p.z;
    }
    wsum[li] = s;
    wmax[li] = mx;
    wtgt[li] = t;
    workgroupBarrier();
    for (var w = 32u; w > 0u; w >>= 1u) {
        if (li < w) {
            wsum[li] += wsum[li + w];
            wmax[li] = max(wmax[li], wmax[li + w]);
            wtgt[li] += wtgt[li + w];
        }
        workgroupBarrier();
    }
    let n = f32(max(P.nw, 1u));
    return vec3<f32>(wsum[0] / n, wmax[0], wtgt[0] / n);
}

@compute @workgroup_size(64)
fn reset_state(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x < 8u) {
        state[id.x] = 0u;
    }
}

// Whether the divergence solve stops at its present iteration (water/dfsph/solver.rs, step 2).
@compute @workgroup_size(64)
fn reduce_div(@builtin(local_invocation_index) li: u32) {
    let r = reduce_all(li);
    if (li != 0u || done()) {
        return;
    }
    let it = state[1];
    state[4] = bitcast<u32>(r.x);
    if (r.x * step_dt.x <= P.tol_divergence && it >= 1u) {
        state[0] = 1u;
    } else if (it == P.max_it) {
        state[2] = 1u;
        state[0] = 1u;
    } else {
        state[1] = it + 1u;
    }
}

@compute @workgroup_size(64)
fn div_finish(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    kappa_v[i] = ksum[i] * step_dt.x;
}

// ---- 3. other accelerations ----

@compute @workgroup_size(64)
fn df_normals(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let x = xw[i].xyz;
    let c = gcoords(x);
    let h2 = P.h * P.h;
    var g = vec3<f32>(0.0);
    for (var dz = -1; dz <= 1; dz++) {
        for (var dy = -1; dy <= 1; dy++) {
            for (var dx = -1; dx <= 1; dx++) {
                let q = c + vec3<i32>(dx, dy, dz);
                if (!gvalid(q)) {
                    continue;
                }
                let cell = gkey(q);
                for (var m = gstart[cell]; m < gstart[cell + 1u]; m++) {
                    let j = gsorted[m];
                    let e = x - xw[j].xyz;
                    let r2 = dot(e, e);
                    if (j == i || r2 >= h2) {
                        continue;
                    }
                    g += cubic_grad(e, sqrt(r2)) * (xw[j].w / rho[j]);
                }
            }
        }
    }
    normals[i] = vec4<f32>(g * P.h, 0.0);
}

// Gravity and the interactions' accelerations, surface tension, adhesion and viscosity, as a
// velocity change over the substep into aw.
@compute @workgroup_size(64)
fn other(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let x = xw[i].xyz;
    let v = vw[i].xyz;
    let c = gcoords(x);
    let h2 = P.h * P.h;
    var tension = vec3<f32>(0.0);
    var adhesion = vec3<f32>(0.0);
    var visc = vec3<f32>(0.0);
    var viscb = vec3<f32>(0.0);
    var fluid_n = 1u;   // water within the support, itself included
    var solid_n = 0u;   // boundary samples within the support
    let scale = ADHESION_SCALE / (P.h * P.h * P.h);
    for (var dz = -1; dz <= 1; dz++) {
        for (var dy = -1; dy <= 1; dy++) {
            for (var dx = -1; dx <= 1; dx++) {
                let q = c + vec3<i32>(dx, dy, dz);
                if (!gvalid(q)) {
                    continue;
                }
                let cell = gkey(q);
                for (var m = gstart[cell]; m < gstart[cell + 1u]; m++) {
                    let j = gsorted[m];
                    let xij = x - xw[j].xyz;
                    let r2 = dot(xij, xij);
                    if (j == i || r2 >= h2) {
                        continue;
                    }
                    let r = sqrt(r2);
                    let mj = xw[j].w;
                    fluid_n++;
                    if (P.gamma > 0.0) {
                        let kij = 2.0 * P.rho0 / (rho[i] + rho[j]);
                        var t = normals[i].xyz - normals[j].xyz;
                        if (r > 1e-9 * P.h) {
                            t += xij * (mj * cohesion(r) / r);
                        }
                        tension += t * kij;
                    }
                    if (P.nu > 0.0) {
                        let vij = v - vw[j].xyz;
                        visc += cubic_grad(xij, r)
                            * (mj / rho[j] * dot(vij, xij) / (r2 + 0.01 * h2));
                    }
                }
                for (var m = bstart[cell]; m < bstart[cell + 1u]; m++) {
                    let b = bsamples[m];
                    let xib = x - b.xyz;
                    let r2 = dot(xib, xib);
                    if (r2 >= h2) {
                        continue;
                    }
                    let r = sqrt(r2);
                    solid_n++;
                    if (P.beta > 0.0 && r > 1e-9 * P.h) {
                        adhesion += xib * (b.w * scale * adhesion_shape(r / P.h) / r);
                    }
                    if (P.nu > 0.0) {
                        viscb += cubic_grad(xib, r) * (b.w * dot(v, xib) / (r2 + 0.01 * h2));
                    }
                }
            }
        }
    }
    var a = ew[i].xyz;
    if (P.gamma > 0.0) {
        a -= tension * P.gamma;
    }
    if (P.beta > 0.0) {
        a -= adhesion * (P.beta * P.rho0);
        a += wall_adhesion(x) * (P.beta * P.rho0);
    }
    if (P.nu > 0.0) {
        a += (visc + viscb + wall_drag(x, v)) * (10.0 * P.nu);
    }
    let dt = step_dt.x;
    var after = v + a * dt;
    // Contact-line friction on a film touching the solid (the CPU's `film_weight`).
    let touching = solid_n > 0u || any(wgrad[i].xyz != vec3<f32>(0.0));
    if (P.friction > 0.0 && touching) {
        let w = clamp((FILM_FULL * P.full - f32(fluid_n)) / (FILM_SPAN * P.full), 0.0, 1.0);
        after = after / (1.0 + dt * P.friction * w);
    }
    aw[i] = vec4<f32>(after - v, 0.0);
}

@compute @workgroup_size(64)
fn add_dv(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    vw[i] = vec4<f32>(vw[i].xyz + aw[i].xyz, 0.0);
}

// XSPH: the velocity change towards the neighbours' average, into aw.
@compute @workgroup_size(64)
fn xsph(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let x = xw[i].xyz;
    let v = vw[i].xyz;
    let c = gcoords(x);
    let h2 = P.h * P.h;
    var a = vec3<f32>(0.0);
    for (var dz = -1; dz <= 1; dz++) {
        for (var dy = -1; dy <= 1; dy++) {
            for (var dx = -1; dx <= 1; dx++) {
                let q = c + vec3<i32>(dx, dy, dz);
                if (!gvalid(q)) {
                    continue;
                }
                let cell = gkey(q);
                for (var m = gstart[cell]; m < gstart[cell + 1u]; m++) {
                    let j = gsorted[m];
                    let e = x - xw[j].xyz;
                    let r2 = dot(e, e);
                    if (j == i || r2 >= h2) {
                        continue;
                    }
                    a += (vw[j].xyz - v) * (xw[j].w / rho[j] * cubic_w(sqrt(r2)));
                }
            }
        }
    }
    aw[i] = vec4<f32>(a * P.xsph, 0.0);
}

// ---- 4. constant-density solve ----

@compute @workgroup_size(64)
fn dens_prep(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let most = CORRECTION_SPEED * step_dt.x / P.spacing;
    tgt[i] = max(rho[i] / P.rho0 - 1.0 - most, 0.0);
    vbefore[i] = vw[i];
}

@compute @workgroup_size(64)
fn dens_err(@builtin(global_invocation_id) id: vec3<u32>,
            @builtin(local_invocation_index) li: u32,
            @builtin(workgroup_id) wg: vec3<u32>) {
    let i = id.x;
    var e = 0.0;
    var t = 0.0;
    if (!done() && i < P.nw) {
        t = tgt[i];
        // A particle the solve cannot move (no kernel gradient) is left out.
        if (factor[i] > 0.0) {
            let predicted = max(rho[i] / P.rho0 + step_dt.x * rate(i), 1.0) - 1.0;
            e = max(predicted - t, 0.0);
        }
        res[i] = e;
    }
    write_partial(li, wg.x, e, e, t);
}

@compute @workgroup_size(64)
fn dens_warm(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let dt = step_dt.x;
    var k = 0.0;
    if (res[i] > 0.0) {
        k = 0.5 * min(kappa[i], 2.5e-4) / (dt * dt);
    }
    ksum[i] = k;
    kk[i] = k;
}

@compute @workgroup_size(64)
fn set_k_dens(@builtin(global_invocation_id) id: vec3<u32>) {
    if (done()) {
        return;
    }
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let dt = step_dt.x;
    let k = RELAX * res[i] * factor[i] / (dt * dt);
    kk[i] = k;
    ksum[i] += k;
}

// Whether the constant-density solve stops at its present iteration (water/dfsph/solver.rs, step 4).
@compute @workgroup_size(64)
fn reduce_dens(@builtin(local_invocation_index) li: u32) {
    let r = reduce_all(li);
    if (li != 0u || done()) {
        return;
    }
    let it = state[1];
    state[4] = bitcast<u32>(r.x);
    state[5] = bitcast<u32>(r.x + r.z);
    state[6] = bitcast<u32>(r.y);
    if (r.x <= P.tol_density && r.y <= PEAK * P.tol_density && it >= 2u) {
        state[0] = 1u;
    } else if (it == P.max_it) {
        state[2] = select(0u, 1u, r.x > P.tol_density);
        state[0] = 1u;
    } else {
        state[1] = it + 1u;
    }
}

// The relaxing particles' kick bounded, the stiffness kept for the next warm start, and the
// solid's pressure impulse on the water added up.
@compute @workgroup_size(64)
fn dens_finish(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.nw) {
        return;
    }
    let x = xw[i].xyz;
    var relaxing = tgt[i] > 0.0;
    if (!relaxing) {
        let c = gcoords(x);
        let h2 = P.h * P.h;
        for (var dz = -1; dz <= 1; dz++) {
            for (var dy = -1; dy <= 1; dy++) {
                for (var dx = -1; dx <= 1; dx++) {
                    let q = c + vec3<i32>(dx, dy, dz);
                    if (!gvalid(q)) {
                        continue;
                    }
                    let cell = gkey(q);
                    for (var m = gstart[cell]; m < gstart[cell + 1u]; m++) {
                        let j = gsorted[m];
                        let e = x - xw[j].xyz;
                        if (j != i && dot(e, e) < h2 && tgt[j] > 0.0) {
                            relaxing = true;
                        }
                    }
                }
            }
        }
    }
    let v0 = vbefore[i].xyz;
    let dv = vw[i].xyz - v0;
    if (relaxing && length(dv) > RELAXING_KICK) {
        vw[i] = vec4<f32>(v0 + dv * (RELAXING_KICK / length(dv)), 0.0);
    }
    let dt = step_dt.x;
    kappa[i] = ksum[i] * dt * dt;
    let force = -sgrad[i].xyz * (xw[i].w * (ksum[i] + kappa_v[i] / dt));
    impulse[2u * i] = impulse[2u * i] + vec4<f32>(force * dt, 0.0);
}

// ---- 5. positions, with the collision guard (water_shared.wgsl) ----

@compute @workgroup_size(64)
fn df_integrate(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    let dt = step_dt.x;
    let x0 = xw[k].xyz;
    let v = vw[k].xyz;
    let m = collide(x0, x0 + v * dt, v);
    xw[k] = vec4<f32>(m.x, xw[k].w);
    vw[k] = vec4<f32>(m.v, 0.0);
    impulse[2u * k + 1u] = impulse[2u * k + 1u] + vec4<f32>((m.v - v) * xw[k].w, 0.0);
    atomicMax(&maxima[0], bitcast<u32>(length(m.v)));
}

@compute @workgroup_size(64)
fn df_scatter_back(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    write_back(k);
    let dt = step_dt.x;
    pressure[water[k]] = select(0.0, kappa[k] * P.rho0 / (dt * dt), dt > 0.0);
}
