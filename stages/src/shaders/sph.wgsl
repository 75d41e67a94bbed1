// SphFluid on the device (stages/src/sph_fluid.rs): the same substep as the CPU path over
// the water particles, gathered into compact arrays; the neighbour grid of grid.wgsl (cell =
// support radius) over them; poly6 density, spiky pressure and viscosity forces with the
// step's speed and acceleration maxima (atomic max on float bits: exact and
// order-independent); symplectic Euler with plane, ice-voxel and wall collisions.
struct Params {
    lo: vec3<f32>, h: f32,          // domain min (m), support radius (m)
    hi: vec3<f32>, radius: f32,     // domain max (m), particle radius (m)
    gravity: vec3<f32>, dt: f32,    // m/s^2, substep (s; set per substep)
    pad: vec3<u32>, nw: u32,        // -, water particles
    ldims: vec3<u32>, nplanes: u32, // ice lattice cells per axis, planes
    lorigin: vec3<f32>, lspacing: f32,
    cs2: f32, rho0: f32, viscosity: f32, restitution: f32,
    spiky: f32, visc: f32, poly: f32, pad3: u32,
    dt_total: f32, pad0: u32, pad1: u32, pad2: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> water: array<u32>;          // store index of water k
@group(0) @binding(2) var<storage, read_write> pos: array<f32>;      // store column, 3 per particle
@group(0) @binding(3) var<storage, read_write> vel: array<f32>;
@group(0) @binding(4) var<storage, read> mass: array<f32>;
@group(0) @binding(5) var<storage, read> ext: array<f32>;
@group(0) @binding(6) var<storage, read_write> density: array<f32>;
@group(0) @binding(7) var<storage, read_write> age: array<f32>;
@group(0) @binding(8) var<storage, read_write> xw: array<vec4<f32>>;  // position, mass
@group(0) @binding(9) var<storage, read_write> vw: array<vec4<f32>>;  // velocity, -
@group(0) @binding(10) var<storage, read_write> aw: array<vec4<f32>>; // acceleration, -
@group(0) @binding(11) var<storage, read_write> ew: array<vec4<f32>>; // external accel., -
@group(0) @binding(12) var<storage, read_write> rho: array<f32>;
@group(0) @binding(13) var<storage, read_write> pressure: array<f32>; // store column
@group(0) @binding(17) var<storage, read_write> maxima: array<atomic<u32>, 2>; // |v|, |a| bits
@group(0) @binding(18) var<storage, read> planes: array<vec4<f32>>; // (height, facing, has rect, -), rect
@group(0) @binding(19) var<storage, read> lattice: array<u32>;
@group(0) @binding(20) var<uniform> step_dt: vec4<f32>;              // x: this substep's dt

fn poly6(r2: f32) -> f32 {
    let h2 = P.h * P.h;
    if (r2 >= h2) {
        return 0.0;
    }
    let d = h2 - r2;
    return P.poly * d * d * d;
}

@compute @workgroup_size(64)
fn gather(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    let i = water[k];
    xw[k] = vec4<f32>(pos[3u * i], pos[3u * i + 1u], pos[3u * i + 2u], mass[i]);
    vw[k] = vec4<f32>(vel[3u * i], vel[3u * i + 1u], vel[3u * i + 2u], 0.0);
    ew[k] = vec4<f32>(ext[3u * i], ext[3u * i + 1u], ext[3u * i + 2u], 0.0);
}

@compute @workgroup_size(64)
fn clear_maxima(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x < 2u) {
        atomicStore(&maxima[id.x], 0u);
    }
}

@compute @workgroup_size(64)
fn densities(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    let x = xw[k].xyz;
    let c = gcoords(x);
    let h2 = P.h * P.h;
    var s = 0.0;
    for (var dz = -1; dz <= 1; dz++) {
        for (var dy = -1; dy <= 1; dy++) {
            for (var dx = -1; dx <= 1; dx++) {
                let q = c + vec3<i32>(dx, dy, dz);
                if (!gvalid(q)) {
                    continue;
                }
                let g = gkey(q);
                for (var m = gstart[g]; m < gstart[g + 1u]; m++) {
                    let j = gsorted[m];
                    let d = x - xw[j].xyz;
                    let r2 = dot(d, d);
                    if (r2 < h2) {
                        s += xw[j].w * poly6(r2);
                    }
                }
            }
        }
    }
    rho[k] = max(s, 1e-6);
}

@compute @workgroup_size(64)
fn forces(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    let x = xw[k].xyz;
    let v = vw[k].xyz;
    let c = gcoords(x);
    let h2 = P.h * P.h;
    let pi = P.cs2 * max(rho[k] - P.rho0, 0.0);
    var a = vec3<f32>(0.0);
    for (var dz = -1; dz <= 1; dz++) {
        for (var dy = -1; dy <= 1; dy++) {
            for (var dx = -1; dx <= 1; dx++) {
                let q = c + vec3<i32>(dx, dy, dz);
                if (!gvalid(q)) {
                    continue;
                }
                let g = gkey(q);
                for (var m = gstart[g]; m < gstart[g + 1u]; m++) {
                    let j = gsorted[m];
                    if (j == k) {
                        continue;
                    }
                    let d = x - xw[j].xyz;
                    let r2 = dot(d, d);
                    if (r2 >= h2) {
                        continue;
                    }
                    let r = sqrt(r2);
                    let pj = P.cs2 * max(rho[j] - P.rho0, 0.0);
                    var dir = vec3<f32>(0.0, 1.0, 0.0);
                    if (r > 1e-9) {
                        dir = d / r;
                    }
                    let w = (P.h - r) * (P.h - r);
                    let mj = xw[j].w;
                    a -= mj * (pi + pj) / (2.0 * rho[j]) * P.spiky * w * dir / rho[k];
                    a += P.viscosity * mj * (vw[j].xyz - v) / rho[j] * P.visc * (P.h - r) / rho[k];
                }
            }
        }
    }
    a = a + P.gravity + ew[k].xyz;
    aw[k] = vec4<f32>(a, 0.0);
    atomicMax(&maxima[0], bitcast<u32>(length(v)));
    atomicMax(&maxima[1], bitcast<u32>(length(a)));
}

fn ice_at(c: vec3<i32>) -> bool {
    if (any(c < vec3<i32>(0)) || any(vec3<u32>(c) >= P.ldims)) {
        return false;
    }
    let u = vec3<u32>(c);
    return lattice[u.x + P.ldims.x * (u.y + P.ldims.y * u.z)] != 0xffffffffu;
}

const FACES = array<vec3<i32>, 6>(
    vec3<i32>(1, 0, 0), vec3<i32>(-1, 0, 0), vec3<i32>(0, 1, 0),
    vec3<i32>(0, -1, 0), vec3<i32>(0, 0, 1), vec3<i32>(0, 0, -1),
);

@compute @workgroup_size(64)
fn integrate(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    let dt = step_dt.x;
    let e = P.restitution;
    let x0 = xw[k].xyz;
    var vi = vw[k].xyz + aw[k].xyz * dt;
    var xi = x0 + vi * dt;
    for (var p = 0u; p < P.nplanes; p++) {
        let pl = planes[2u * p];
        let rect = planes[2u * p + 1u];
        if (pl.z > 0.5 && (xi.x < rect.x || xi.x > rect.z || xi.z < rect.y || xi.z > rect.w)) {
            continue;
        }
        let hgt = pl.x;
        if (pl.y > 0.0) {
            if (x0.y >= hgt - P.radius && xi.y < hgt + P.radius) {
                xi.y = hgt + P.radius;
                vi.y = -e * min(vi.y, 0.0);
            }
        } else {
            if (x0.y <= hgt + P.radius && xi.y > hgt - P.radius) {
                xi.y = hgt - P.radius;
                vi.y = -e * max(vi.y, 0.0);
            }
        }
    }
    // Ice voxels: a particle that ends inside one leaves through its nearest open face.
    let c = vec3<i32>(floor((xi - P.lorigin) / P.lspacing));
    if (ice_at(c)) {
        let centre = P.lorigin + (vec3<f32>(c) + vec3<f32>(0.5)) * P.lspacing;
        let local = (xi - centre) / P.lspacing;
        var best = -1;
        var best_depth = 0.0;
        for (var f = 0; f < 6; f++) {
            if (ice_at(c + FACES[f])) {
                continue;
            }
            let depth = 0.5 - dot(local, vec3<f32>(FACES[f]));
            if (best < 0 || depth < best_depth) {
                best = f;
                best_depth = depth;
            }
        }
        if (best >= 0) {
            let n = vec3<f32>(FACES[best]);
            xi += n * (best_depth * P.lspacing + 1e-4 * P.lspacing);
            let vn = dot(vi, n);
            if (vn < 0.0) {
                vi -= (1.0 + e) * vn * n;
            }
        }
    }
    for (var a = 0; a < 3; a++) {
        if (xi[a] < P.lo[a] + P.radius) {
            xi[a] = P.lo[a] + P.radius;
            vi[a] = -e * min(vi[a], 0.0);
        } else if (xi[a] > P.hi[a] - P.radius) {
            xi[a] = P.hi[a] - P.radius;
            vi[a] = -e * max(vi[a], 0.0);
        }
    }
    xw[k] = vec4<f32>(xi, xw[k].w);
    vw[k] = vec4<f32>(vi, 0.0);
}

@compute @workgroup_size(64)
fn scatter_back(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    let i = water[k];
    let x = xw[k];
    let v = vw[k];
    pos[3u * i] = x.x;
    pos[3u * i + 1u] = x.y;
    pos[3u * i + 2u] = x.z;
    vel[3u * i] = v.x;
    vel[3u * i + 1u] = v.y;
    vel[3u * i + 2u] = v.z;
    density[i] = rho[k];
    pressure[i] = P.cs2 * max(rho[k] - P.rho0, 0.0);
    age[i] = age[i] + P.dt_total;
}
