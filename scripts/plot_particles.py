#!/usr/bin/env python3
"""Side view of a run's particles: a slab through the domain's middle (|z - z_mid| < slab),
ice and water coloured apart, one panel per particle file given.

    python3 scripts/plot_particles.py OUT.png run/particles/particles_00000.vtp ...

Reads the VTK PolyData files with VTK's own reader (pip install vtk matplotlib).
"""
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import vtk
from vtk.util.numpy_support import vtk_to_numpy


def read(path):
    r = vtk.vtkXMLPolyDataReader()
    r.SetFileName(path)
    r.Update()
    d = r.GetOutput()
    x = vtk_to_numpy(d.GetPoints().GetData())
    pd = d.GetPointData()
    phase = vtk_to_numpy(pd.GetArray("phase"))
    temp = vtk_to_numpy(pd.GetArray("temperature"))
    return x, phase, temp


def main():
    out, files = sys.argv[1], sys.argv[2:]
    fig, axes = plt.subplots(1, len(files), figsize=(4 * len(files), 4.2), squeeze=False)
    for ax, f in zip(axes[0], files):
        x, phase, temp = read(f)
        zmid = 0.5 * (x[:, 2].min() + x[:, 2].max())
        slab = 0.5 * (x[:, 2].max() - x[:, 2].min()) / 6
        keep = np.abs(x[:, 2] - zmid) < slab
        ice, water = keep & (phase == 0), keep & (phase == 1)
        ax.scatter(x[water, 0], x[water, 1], s=3, c="#4fa3e0", label=f"water ({(phase == 1).sum()})")
        ax.scatter(x[ice, 0], x[ice, 1], s=4, c="#c0392b",
                        label=f"ice ({(phase == 0).sum()})")
        ax.set_aspect("equal")
        ax.set_title(f.split("/")[-1], fontsize=9)
        ax.legend(fontsize=7, loc="lower right" if x[:, 1].max() - x[:, 1].min() < 0.3 * (x[:, 0].max() - x[:, 0].min()) else "upper right")
        ax.set_xlabel("x (m)")
    axes[0][0].set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main()
