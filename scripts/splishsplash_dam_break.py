#!/usr/bin/env python3
"""The dam break of configs/studies/references/dam_break.ron in SPlisHSPlasH (the reference
SPH code, `pip install pysplishsplash`), side by side with icemelt (docs/water.md).

Same particles (10 x 20 x 4 of a / 10, a = 2.25 in, 0.085 spacings off the walls), the same
tank (5a x 0.15 m x 4.17 spacings, the walls as volume maps, Bender et al. 2019), DFSPH with
the same tolerances (0.1% density, 1% divergence), cubic kernel of support two spacings, CFL
0.4 spacings per step capped at 3 ms (icemelt's 0.125 sqrt(spacing / g)), kinematic
viscosity 1e-4 m^2/s against the fluid and the walls, no surface tension. Writes one JSON
line: ms per step (median over the run), steps, and per 5 ms frame the front (m) and the
95th percentile and mean of rho / rho_0.

Status (issue 22): the first step of this slice blows up in SPlisHSPlasH (p95 density 2.3-2.7
rho_0, particles through the floor and side walls), so its figures are not a valid comparison
yet; docs/water.md says what was tried.

Usage: OMP_NUM_THREADS=2 python3 scripts/splishsplash_dam_break.py OUT_DIR
(the wheel bundles a libGLdispatch that clashes with the system's libGLX: run it with
LD_PRELOAD=/lib/x86_64-linux-gnu/libGLdispatch.so.0 where import segfaults).
"""
import json
import os
import sys
import time

import numpy as np
import pysplishsplash as sph

A = 0.05715
S = A / 10
OFF = 0.085 * S
TANK = (5 * A, 0.15, 4.17 * S)
FRAME = 0.005
FRAMES = 38


def scene(out):
    box = os.path.join(os.path.dirname(sys.executable), "data/models/UnitBox.obj")
    return {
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
                "maxError": 0.1,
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
                "translation": [TANK[0] / 2, TANK[1] / 2, TANK[2] / 2],
                "scale": list(TANK),
                "isDynamic": False,
                "isWall": True,
                "mapInvert": True,
                "mapThickness": 0.0,
                # About one spacing per cell over the box and its margin (the map is interpolated:
                # coarser cells let the thin slab leak).
                "mapResolution": [80, 60, 36],
            }
        ],
        "FluidBlocks": [
            {
                "denseMode": 0,
                # SPlisHSPlasH puts round(extent / diameter) - 1 particles along an axis, the
                # first a diameter in: a block one spacing larger each way than icemelt's.
                "start": [OFF - 0.5 * S, OFF - 0.5 * S, OFF - 0.5 * S],
                "end": [OFF + 10.5 * S, OFF + 20.5 * S, OFF + 4.5 * S],
                "translation": [0, 0, 0],
                "scale": [1, 1, 1],
            }
        ],
    }


def main():
    out = os.path.abspath(sys.argv[1] if len(sys.argv) > 1 else "out/splishsplash")
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "dam_break.json")
    with open(path, "w") as f:
        json.dump(scene(out), f, indent=1)
    base = sph.Exec.SimulatorBase()
    base.init(["SPlisHSPlasH", "--no-gui", "--no-cache", "--output-dir", out, path], "dam_break")
    base.setUseGUI(False)
    base.initSimulation()
    sim = sph.Simulation.getCurrent()
    fluid = sim.getFluidModel(0)
    tm = sph.TimeManager.getCurrent()
    n = fluid.numActiveParticles()
    lowest = np.array([fluid.getPosition(i) for i in range(n)]).min(axis=0)
    assert n == 800 and np.allclose(lowest, OFF + 0.5 * S, atol=1e-6), (n, lowest)
    rho0 = fluid.getDensity0()

    def measure():
        x = np.array([fluid.getPosition(i) for i in range(n)])
        rho = np.array([fluid.getDensity(i) for i in range(n)]) / rho0
        return {
            "t": tm.getTime(),
            "front": float(x[:, 0].max() + 0.5 * S),
            "p95": float(np.percentile(rho, 95)),
            "mean": float(rho.mean()),
        }

    frames, step_ms = [measure()], []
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
    print(
        json.dumps(
            {
                "code": "SPlisHSPlasH " + getattr(sph, "__version__", "2.19"),
                "particles": n,
                "steps": len(step_ms),
                "ms_per_step_median": float(np.median(step_ms)),
                "ms_total": float(np.sum(step_ms)),
                "frames": frames,
            }
        )
    )
    base.cleanup()


if __name__ == "__main__":
    main()
