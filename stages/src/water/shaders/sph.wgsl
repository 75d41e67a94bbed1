// SphFluid on the device (stages/src/water/sph/): the same substep as the CPU path over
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

@compute @workgroup_size(64)
fn integrate(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    let dt = step_dt.x;
    let x0 = xw[k].xyz;
    let vi = vw[k].xyz + aw[k].xyz * dt;
    let m = collide(x0, x0 + vi * dt, vi);
    xw[k] = vec4<f32>(m.x, xw[k].w);
    vw[k] = vec4<f32>(m.v, 0.0);
}

@compute @workgroup_size(64)
fn scatter_back(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= P.nw) {
        return;
    }
    write_back(k);
    pressure[water[k]] = P.cs2 * max(rho[k] - P.rho0, 0.0);
}
