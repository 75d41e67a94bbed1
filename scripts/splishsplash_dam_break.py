#!/usr/bin/env python3
"""The dam break of configs/studies/references/dam_break.ron in icemelt and in SPlisHSPlasH
(the reference SPH code, `pip install pysplishsplash`), side by side (docs/water.md).

Both codes get the same 10 x 20 x 4 particles of a / 10 (a = 2.25 in, Martin & Moyce's
n^2 = 2 column) on the same lattice, DFSPH with the same tolerances (0.1% mean density error,
1% divergence), the cubic kernel of support two spacings, a CFL of 0.4 spacings per step
(SPlisHSPlasH's `cflFactor` 1) capped at icemelt's 0.125 sqrt(spacing / g), and a kinematic
viscosity of 1e-4 m^2/s against the fluid and the walls, without surface tension.

The walls differ in one way, on purpose. SPlisHSPlasH's volume maps (Bender et al. 2019)
integrate a boundary that is 1 inside the solid and W(d) / W(0) for a distance d < h out
into the fluid, so its water rests about 1.5 spacings from a wall (a block laid 0.585
spacings off its walls, as icemelt's, starts at 1.9 rho_0 and explodes in its first step;
1.3 spacings: p95 1.21; 1.4: 1.008; 1.5: 1.0000). icemelt's maps integrate the solid alone
and its water rests 0.585 spacings off. So SPlisHSPlasH's tank is made larger by the
difference on every side: the water has the same shape, the same room to run, and starts at
rest in both codes. The front is measured the same way in both, from the water's back face
at t = 0 (`Z = (x_front - x_back(0)) / a`, a = 10 spacings), and the density is each code's
own (its boundary included).

Usage:
  OMP_NUM_THREADS=2 LD_PRELOAD=/lib/x86_64-linux-gnu/libGLdispatch.so.0 \\
    python3 scripts/splishsplash_dam_break.py --icemelt target/release/icemelt --rounds 3 OUT
runs icemelt and SPlisHSPlasH one after the other, `--rounds` times each (alternating, so
both see the same machine), and prints a Markdown table of the medians and one JSON line
per run. (The wheel bundles a libGLdispatch that clashes with the system's libGLX: without
the LD_PRELOAD its import segfaults on Ubuntu 24.04.) `--only-splishsplash OUT` runs
SPlisHSPlasH once and prints its JSON line (what the alternation calls).
"""
import argparse
import glob
import json
import os
import subprocess
import sys
import time

import numpy as np

A = 0.05715
S = A / 10
NX, NY, NZ = 10, 20, 4
# icemelt: the first particle's centre 0.585 spacings off each wall; SPlisHSPlasH 1.5.
ICEMELT_GAP = 0.585 * S
SPH_GAP = 1.5 * S
EXTRA = SPH_GAP - ICEMELT_GAP
# icemelt's tank (configs/studies/references/dam_break.ron), and SPlisHSPlasH's, larger by
# EXTRA on each side.
ICEMELT_TANK = (5 * A, 0.15, (NZ + 0.17) * S)
TANK = tuple(t + 2 * EXTRA for t in ICEMELT_TANK)
FRAME = 0.005
FRAMES = 38
# Martin & Moyce (1952), a = 2.25 in: (T, Z), as stages/src/measure/water_probe.rs.
MM225 = [(0.832, 1.217), (1.219, 1.474), (1.997, 2.292), (2.547, 2.995), (3.345, 4.134)]


def mm(t):
    for (t0, z0), (t1, z1) in zip(MM225, MM225[1:]):
        if t0 <= t <= t1:
            return z0 + (t - t0) / (t1 - t0) * (z1 - z0)
    return None


def summary(code, tol, frames, step_ms, steps, threads):
    """The comparison's figures from per-frame (t, x_front, x_back0, p95, mean)."""
    scale = (2 * 9.81 / A) ** 0.5
    errs = []
    for f in frames:
        want = mm(f["t"] * scale)
        if want is not None:
            errs.append(f["z"] / want - 1)
    return {
        "code": code,
        "density_tolerance": tol,
        "threads": threads,
        "particles": NX * NY * NZ,
        "steps": steps,
        "ms_per_step": step_ms,
        "front_rms": float(np.sqrt(np.mean(np.square(errs)))),
        "front_frames": len(errs),
        # Frame 0 is the lattice as laid (before any step): left out, as in the study.
        "density_p95_max": max(f["p95"] for f in frames[1:]),
        "density_mean_max": max(f["mean"] for f in frames[1:]),
        "frames": frames,
    }


def splishsplash(out, tol):
    import pysplishsplash as sph

    box = os.path.join(os.path.dirname(sys.executable), "data/models/UnitBox.obj")
    # SPlisHSPlasH puts round(extent / diameter) - 1 particles along an axis, the first a
    # diameter in: the block is one spacing larger each way than the particles' span.
    lo = SPH_GAP - S
    scene = {
        "Configuration": {
            "particleRadius": S / 2,
            "simulationMethod": 4,
            "gravitation": [0, -9.81, 0],
            "timeStepSize": 0.001,
            "cflMethod": 1,
            "cflFactor": 1.0,
            "cflMaxTimeStepSize": 0.125 * (S / 9.81) ** 0.5,
            "stopAt": FRAMES * FRAME,
            "kernel": 0,
            "gradKernel": 0,
            "boundaryHandlingMethod": 2,
            "enableVTKExport": False,
            "enablePartioExport": False,
            "DFSPH": {
                "minIterations": 2,
                "maxIterations": 1000,
                "maxError": 100 * tol,
                "maxIterationsV": 1000,
                "maxErrorV": 1.0,
                "enableDivergenceSolver": True,
            },
        },
        "Materials": [
            {
                "id": "Fluid",
                "density0": 1000,
                "viscosityMethod": 1,
                "Standard viscosity": {"viscosity": 1e-4, "boundaryViscosity": 1e-4},
            }
        ],
        "RigidBodies": [
            {
                "geometryFile": box,
                "translation": [t / 2 for t in TANK],
                "scale": list(TANK),
                "isDynamic": False,
                "isWall": True,
                "mapInvert": True,
                "mapThickness": 0.0,
                # About one cell per spacing (SPlisHSPlasH's own dam break uses two).
                "mapResolution": [round(TANK[0] / S) + 4, round(TANK[1] / S) + 4, round(TANK[2] / S) + 4],
            }
        ],
        "FluidBlocks": [
            {
                "denseMode": 0,
                "start": [lo] * 3,
                "end": [lo + (NX + 1) * S, lo + (NY + 1) * S, lo + (NZ + 1) * S],
                "translation": [0, 0, 0],
                "scale": [1, 1, 1],
            }
        ],
    }
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "dam_break.json")
    with open(path, "w") as f:
        json.dump(scene, f, indent=1)
    base = sph.Exec.SimulatorBase()
    base.init(["SPlisHSPlasH", "--no-gui", "--no-cache", "--output-dir", out, path], "dam_break")
    base.setUseGUI(False)
    base.initSimulation()
    sim = sph.Simulation.getCurrent()
    fluid = sim.getFluidModel(0)
    tm = sph.TimeManager.getCurrent()
    n = fluid.numActiveParticles()
    x0 = np.array([fluid.getPosition(i) for i in range(n)])
    assert n == NX * NY * NZ and np.allclose(x0.min(axis=0), SPH_GAP, atol=1e-6), (n, x0.min(axis=0))
    back = x0[:, 0].min() - 0.5 * S
    rho0 = fluid.getDensity0()

    def measure(first=False):
        x = np.array([fluid.getPosition(i) for i in range(n)])
        rho = np.array([fluid.getDensity(i) for i in range(n)]) / rho0
        return {
            "t": tm.getTime(),
            "z": float((x[:, 0].max() + 0.5 * S - back) / A),
            "p95": float(np.percentile(rho, 95)) if not first else None,
            "mean": float(rho.mean()) if not first else None,
        }

    frames, step_ms = [measure(first=True)], []
    clock = {"end": None, "next": FRAME}

    def after_step():
        # The step's time: from the end of the last callback to the start of this one.
        start = time.perf_counter()
        if clock["end"] is not None:
            step_ms.append(1e3 * (start - clock["end"]))
        if tm.getTime() >= clock["next"] - 1e-9:
            frames.append(measure())
            clock["next"] += FRAME
        clock["end"] = time.perf_counter()

    base.setTimeStepCB(after_step)
    clock["end"] = time.perf_counter()
    base.runSimulation()
    base.cleanup()
    threads = int(os.environ.get("OMP_NUM_THREADS", "0"))
    return summary("SPlisHSPlasH 2.19", tol, frames, float(np.median(step_ms)), len(step_ms) + 1, threads)


def icemelt(binary, scene, out, threads, tol):
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    subprocess.run(
        [
            binary, "run", scene, "--threads", str(threads), "--out", out, "--set", "output_every=1",
            "--set", f"stages.SphFluid.pressure=DivergenceFree((density_tolerance: {tol}, max_iterations: 1000))",
        ],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    timings = json.load(open(os.path.join(out, "timings.json")))
    fluid = next(s for s in timings["stages"] if s["name"] == "SphFluid")
    steps = round(timings["average_counts"]["sph_substeps"] * timings["frames"])
    frames, back = [], None
    for path in sorted(glob.glob(os.path.join(out, "particles", "particles_*.vtp"))):
        r = vtk.vtkXMLPolyDataReader()
        r.SetFileName(path)
        r.Update()
        d = r.GetOutput()
        x = vtk_to_numpy(d.GetPoints().GetData())
        rho = vtk_to_numpy(d.GetPointData().GetArray("density")) / 1000.0
        k = int(path[-9:-4])
        if back is None:
            back = x[:, 0].min() - 0.5 * S
        frames.append(
            {
                "t": k * FRAME,
                "z": float((x[:, 0].max() + 0.5 * S - back) / A),
                "p95": float(np.percentile(rho, 95)),
                "mean": float(rho.mean()),
            }
        )
    # The stage's time per frame over its substeps: its mean per substep.
    return summary("icemelt", tol, frames, fluid["total_ms"] / steps, steps, threads)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--icemelt", help="the icemelt binary; without it only SPlisHSPlasH runs")
    p.add_argument("--scene", default="configs/studies/references/dam_break.ron")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--tolerances", default="0.001", help="density tolerances, comma-separated (0.001 = 0.1%%)"
    )
    p.add_argument("--only-splishsplash", action="store_true")
    a = p.parse_args()
    out = os.path.abspath(a.out)
    if a.only_splishsplash or not a.icemelt:
        print(json.dumps(splishsplash(out, float(a.tolerances))))
        return
    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads))
    runs = []
    tols = [float(t) for t in a.tolerances.split(",")]
    for k in range(a.rounds):
        for tol in tols:
            runs.append(icemelt(a.icemelt, a.scene, os.path.join(out, f"icemelt_{tol}_{k}"), a.threads, tol))
            print(json.dumps({q: v for q, v in runs[-1].items() if q != "frames"}), flush=True)
            res = subprocess.run(
                [
                    sys.executable, __file__, "--only-splishsplash", "--tolerances", str(tol),
                    os.path.join(out, f"splishsplash_{tol}_{k}"),
                ],
                env=env,
                check=True,
                capture_output=True,
                text=True,
            )
            # SPlisHSPlasH logs to stdout: the result is the line that is a JSON object.
            line = next(l for l in res.stdout.splitlines() if l.startswith('{"'))
            runs.append(json.loads(line))
            print(json.dumps({q: v for q, v in runs[-1].items() if q != "frames"}), flush=True)
    print()
    print(
        f"| code | density tolerance | steps | ms per step (median of {a.rounds}) | ms for the run | "
        "front RMS vs Martin & Moyce | density p95 (max over frames) | mean density (max) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for tol in tols:
        for code in ("icemelt", "SPlisHSPlasH 2.19"):
            mine = [r for r in runs if r["code"] == code and r["density_tolerance"] == tol]
            med = lambda key: float(np.median([r[key] for r in mine]))
            total = float(np.median([r["ms_per_step"] * r["steps"] for r in mine]))
            print(
                f"| {code} | {100 * tol:g}% | {mine[0]['steps']} | {med('ms_per_step'):.2f} | {total:.0f} | "
                f"{med('front_rms'):.3f} | {med('density_p95_max'):.4f} | {med('density_mean_max'):.4f} |"
            )


if __name__ == "__main__":
    main()
