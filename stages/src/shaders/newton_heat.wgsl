// AirHeat on the GPU: the heat each particle takes from the air over one step, integrated
// exactly (stages/src/air_heat.rs::newton_heat, in f32). One invocation per particle.
struct Params {
    ta: f32,  // air temperature, K
    dt: f32,  // thermal step, s
    n: u32,   // particles
    pad: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> g: array<f32>;   // conductance h A, W/K (0: not exposed)
@group(0) @binding(2) var<storage, read> mc: array<f32>;  // heat capacity m c, J/K
@group(0) @binding(3) var<storage, read> t: array<f32>;   // temperature, K
@group(0) @binding(4) var<storage, read> tm: array<f32>;  // melting point, K
@group(0) @binding(5) var<storage, read_write> q: array<f32>; // heat taken, J

// 1 - exp(-x), accurate for small x.
fn one_minus_exp(x: f32) -> f32 {
    if (x < 1e-3) {
        return x * (1.0 - x * (0.5 - x / 6.0));
    }
    return 1.0 - exp(-x);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.n) {
        return;
    }
    let G = g[i];
    if (G <= 0.0 || P.dt <= 0.0) {
        q[i] = 0.0;
        return;
    }
    let T = t[i];
    let Tm = tm[i];
    let Ta = P.ta;
    let C = mc[i];
    if (T >= Tm && Ta >= Tm) {
        q[i] = G * (Ta - Tm) * P.dt;
        return;
    }
    let tau = C / G;
    if (Ta > Tm && T < Tm) {
        let ts = tau * log((Ta - T) / (Ta - Tm));
        if (P.dt <= ts) {
            q[i] = C * (Ta - T) * one_minus_exp(P.dt / tau);
        } else {
            q[i] = C * (Tm - T) + G * (Ta - Tm) * (P.dt - ts);
        }
    } else {
        var goal = Ta;
        if (T > Tm) {
            goal = max(Tm, Ta);
        }
        q[i] = C * (goal - T) * one_minus_exp(P.dt / tau);
    }
}
