//! Conduction against the analytic answers of docs/method.md, Cases with known answers.

use icemelt_framework::glam::IVec3;
use icemelt_framework::scene::load_text;
use icemelt_framework::Simulation;

fn sim(text: &str) -> Simulation {
    let reg = icemelt_stages::registry();
    let loaded =
        load_text(text, "test.ron", ".".into(), &[], &reg).unwrap_or_else(|e| panic!("{e}"));
    let mut s = Simulation::new(loaded, &reg, "models".into()).unwrap();
    s.init().unwrap();
    s
}

fn temperature_at(s: &Simulation, c: IVec3) -> f64 {
    let p = s.store.lattice().unwrap().at(c).expect("a particle there") as usize;
    s.store.read::<f32>("temperature").unwrap()[p] as f64
}

/// A held-temperature reservoir: enormous heat capacity, ice conductivity.
const RESERVOIR: &str = "material: (specific_heat: 1e12), temperature: 260.0";

/// Ice alpha = k / (rho c), m^2/s.
const ALPHA: f64 = 2.2 / (917.0 * 2100.0);

/// Slab of thickness l = 2 cm between faces held at T_s: the slowest mode decays with time
/// constant l^2 / (pi^2 alpha) = 35.5 s. 19 ice cells of 1 mm sit between two held cells, so
/// the held temperatures are exactly l apart. The discrete Laplacian's slowest eigenvalue is
/// 0.2% off the continuum one and explicit time stepping ~0.6%; the test allows 2%.
#[test]
fn slab_decays_with_the_analytic_time_constant() {
    // Explicit in its own substeps; backward Euler in 20 steps of 0.5 s a frame (its first-order
    // time error slows the slowest mode by dt / (2 tau) = 0.7%).
    for (scheme, substeps) in [("Explicit", 1), ("Implicit", 20)] {
        slab_decays(scheme, substeps);
    }
}

fn slab_decays(scheme: &str, substeps: u32) {
    let text = format!(
        r#"(
        frames: 1, frame_time: 10.0, substeps: {substeps},
        domain: (min: (-0.0005, 0.0, -0.0005), max: (0.0005, 0.021, 0.0005)),
        objects: [
            (shape: Box(size: (0.001, 0.019, 0.001)), center: (0.0, 0.0105, 0.0), temperature: 250.0),
            (shape: Box(size: (0.001, 0.001, 0.001)), center: (0.0, 0.0005, 0.0), {RESERVOIR}),
            (shape: Box(size: (0.001, 0.001, 0.001)), center: (0.0, 0.0205, 0.0), {RESERVOIR}),
        ],
        effects: ["conduction"],
        stages: [(type: "Voxelize", params: (cell: Size(0.001))), (type: "Conduction", params: (scheme: {scheme})), (type: "Diagnostics")],
    )"#
    );
    let mut s = sim(&text);
    assert_eq!(s.store.len(), 21);
    let centre = IVec3::new(0, 10, 0);
    let theta = |s: &Simulation| (temperature_at(s, centre) - 260.0) / (250.0 - 260.0);
    let mut samples = vec![];
    for _ in 0..8 {
        s.step().unwrap();
        samples.push(theta(&s));
    }
    // t = 40 s and 80 s: higher modes (exp(-9 t / tau)) are gone.
    let tau = 40.0 / (samples[3] / samples[7]).ln();
    let expect = 0.02f64.powi(2) / (std::f64::consts::PI.powi(2) * ALPHA);
    assert!((expect - 35.5).abs() < 0.1);
    assert!(
        ((tau - expect) / expect).abs() < 0.02,
        "{scheme}: tau {tau} s vs {expect} s"
    );
    // The amplitude of the slowest mode is 4/pi.
    let amp = samples[3] * (40.0 / expect).exp();
    assert!(
        (amp - 4.0 / std::f64::consts::PI).abs() < 0.03,
        "{scheme}: amplitude {amp}"
    );
}

/// Sphere of radius R held at T_s on its surface: the centre follows
/// theta_c = 2 sum_n (-1)^(n+1) exp(-n^2 pi^2 alpha t / R^2). As in the slab, the temperature
/// is held at the centres of the reservoir cells that touch the ice; for the voxel sphere these
/// lie on a staircase, so R is their mean distance from the centre (16.36 cells for a radius of
/// 16 cells). The decay time constant must match within 2%; theta_c at 10-30 s within 4% (the
/// staircase shifts the mode amplitudes by ~3% at this resolution).
#[test]
fn sphere_centre_follows_the_analytic_series() {
    // Backward Euler in steps of 1/8 s: its time error slows the slowest mode by
    // lambda dt / 2 = 0.7%.
    for (scheme, substeps) in [("Explicit", 1), ("Implicit", 80)] {
        sphere_centre(scheme, substeps);
    }
}

fn sphere_centre(scheme: &str, substeps: u32) {
    let cells = 16.0;
    let r = 0.01;
    let h = r / cells;
    let half = (cells + 2.0) * h;
    let text = format!(
        r#"(
        frames: 1, frame_time: 10.0, substeps: {substeps},
        domain: (min: (-{half}, -{half}, -{half}), max: ({half}, {half}, {half})),
        objects: [
            (shape: Sphere(radius: {r}), center: (0.0, 0.0, 0.0), temperature: 250.0),
            (shape: Box(size: ({b}, {b}, {b})), center: (0.0, 0.0, 0.0), {RESERVOIR}),
        ],
        effects: ["conduction"],
        stages: [(type: "Voxelize", params: (cell: Size({h}))), (type: "Conduction", params: (scheme: {scheme})), (type: "Diagnostics")],
    )"#,
        b = 2.0 * half
    );
    let mut s = sim(&text);
    let object = s.store.read::<u32>("object").unwrap().to_vec();
    let ice = object.iter().filter(|&&o| o == 0).count() as f64;
    let _ = ice;
    let r_eff = {
        let lat = s.store.lattice().unwrap();
        let mut d = vec![];
        for p in 0..s.store.len() {
            let c = s.store.cell_of(p).unwrap();
            if object[p] != 0 {
                continue;
            }
            for f in icemelt_framework::lattice::FACES {
                if let Some(q) = lat.at(c + f) {
                    if object[q as usize] == 1 {
                        d.push(lat.centre(c + f).length() as f64);
                    }
                }
            }
        }
        d.iter().sum::<f64>() / d.len() as f64
    };
    let centre = IVec3::splat(cells as i32 + 1);
    // theta(r, t) = 2 sum (-1)^(n+1) sin(n pi r / R) / (n pi r / R) exp(-n^2 pi^2 alpha t / R^2);
    // the sampled cells sit sqrt(3)/2 cells from the centre.
    let pi = std::f64::consts::PI;
    let theta_at = |t: f64, rad: f64, rr: f64| {
        (1..400)
            .map(|n| {
                let n = n as f64;
                let x = n * pi * rr / rad;
                let shape = if x == 0.0 { 1.0 } else { x.sin() / x };
                2.0 * if n as i64 % 2 == 1 { 1.0 } else { -1.0 }
                    * shape
                    * (-n * n * pi * pi * ALPHA * t / (rad * rad)).exp()
            })
            .sum::<f64>()
    };
    let analytic = |t: f64, rad: f64| theta_at(t, rad, 0.0);
    let sample_r = 3f64.sqrt() / 2.0 * h;
    // docs/method.md's figures for R = 1 cm.
    assert!((analytic(10.0, 0.01) - 0.626).abs() < 2e-3);
    assert!((analytic(30.0, 0.01) - 0.068).abs() < 1e-3);
    let mut theta = vec![];
    for _ in 0..6 {
        s.step().unwrap();
        let c = centre + IVec3::new(-1, -1, -1);
        // The sphere is centred on a lattice vertex: average the 8 cells around it.
        let mut sum = 0.0;
        for k in 0..2 {
            for j in 0..2 {
                for i in 0..2 {
                    sum += temperature_at(&s, c + IVec3::new(i, j, k));
                }
            }
        }
        theta.push((sum / 8.0 - 260.0) / (250.0 - 260.0));
    }
    for (i, th) in theta.iter().enumerate() {
        let t = 10.0 * (i + 1) as f64;
        let a = theta_at(t, r_eff, sample_r);
        eprintln!("t = {t} s: theta_c {th:.4} vs analytic {a:.4} (R {r_eff:.5} m)");
        // The staircase surface changes how much of the uniform initial state falls into each
        // mode (the amplitudes), by ~3% at 16 cells per radius; the decay rate is checked to 2%
        // below.
        if t <= 30.0 {
            assert!(((th - a) / a).abs() < 0.04, "{scheme}, t {t}: {th} vs {a}");
        }
    }
    let tau = 20.0 / (theta[1] / theta[3]).ln();
    let expect = r_eff * r_eff / (std::f64::consts::PI.powi(2) * ALPHA);
    assert!(
        ((tau - expect) / expect).abs() < 0.02,
        "{scheme}: tau {tau} vs {expect}"
    );
}

/// A huge step with wildly different heat capacities stays within the initial temperature
/// range (maximum principle) and conserves the heat moved.
#[test]
fn any_step_size_stays_bounded_and_conserves_heat() {
    // Explicit: three substeps of a limit 10^8 times shorter, held by the flux clip; implicit:
    // one backward-Euler solve, its temperature error under its tolerance (1e-4 K).
    for scheme in ["Explicit", "Implicit"] {
        any_step(scheme);
    }
}

fn any_step(scheme: &str) {
    let text = format!(
        r#"(
        frames: 1, frame_time: 1e5, substeps: 1,
        domain: (min: (-0.004, 0.0, -0.004), max: (0.004, 0.008, 0.004)),
        objects: [
            (shape: Box(size: (0.004, 0.004, 0.004)), center: (0.0, 0.002, 0.0), temperature: 200.0, material: (specific_heat: 1.0)),
            (shape: Box(size: (0.008, 0.004, 0.008)), center: (0.0, 0.006, 0.0), temperature: 270.0),
        ],
        effects: ["conduction"],
        stages: [(type: "Voxelize", params: (cell: Cells(8))), (type: "Conduction", params: (max_substeps: 3, scheme: {scheme})), (type: "Diagnostics")],
    )"#
    );
    let mut s = sim(&text);
    for _ in 0..3 {
        s.step().unwrap();
        let t = s.store.read::<f32>("temperature").unwrap();
        assert!(
            t.iter()
                .all(|&x| (199.999..=270.001).contains(&x) && x.is_finite()),
            "{scheme}: {:?}",
            &t[..8]
        );
    }
    let r = s.step().unwrap();
    let bal = r.get("energy_balance_J").unwrap();
    let stored_scale = 917.0 * 0.004f64 * 0.008 * 0.008 * 2100.0 * 70.0;
    assert!(
        bal.abs() < 1e-6 * stored_scale,
        "{scheme}: energy balance {bal} J"
    );
}
