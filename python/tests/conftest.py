"""Shared fixtures of the Python suite: the repository, the CLI to compare against, scenes."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

import icemelt

REPO = Path(__file__).resolve().parents[2]


def pytest_configure(config):
    # One backend for the whole process (it is chosen once): the CPU, as the CLI runs below.
    icemelt._native.use_backend("cpu")


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def cli() -> Path:
    """The icemelt CLI: ICEMELT_CLI (what tests/integration/python.rs passes), else a built one."""
    env = os.environ.get("ICEMELT_CLI")
    candidates = [Path(env)] if env else [REPO / "target/release/icemelt", REPO / "target/debug/icemelt"]
    for c in candidates:
        if c.is_file():
            return c
    pytest.fail(f"no icemelt CLI at {', '.join(map(str, candidates))}: build it (cargo build --release)")


def run_cli(cli: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(cli), *args], capture_output=True, text=True, check=False)


def write_scene(tmp_path: Path, text: str, name: str = "scene.ron") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# A 1.6 cm ice cube at 1 mm cells (4,096 particles) in hot air: quick, and it makes water.
SMALL = """(
    name: "small",
    seed: 3,
    frames: {frames},
    frame_time: 0.0333333,
    substeps: 2,
    thermal_speedup: 1800.0,
    domain: (min: (-0.02, 0.0, -0.02), max: (0.02, 0.04, 0.02)),
    objects: [(name: "cube", shape: Box(size: (0.016, 0.016, 0.016)), center: (0.0, 0.008, 0.0), temperature: 268.15)],
    planes: [(name: "floor", height: 0.0)],
    air: (temperature: 303.15, coefficient: 40.0),
    effects: ["air", "conduction", "melting", "settling", "surface_water", "drops", "surface"],
    outputs: [{outputs}],
    output_every: {every},
    stages: [
        (type: "Voxelize", params: (cell: Size(0.001))),
        (type: "AirHeat"), (type: "Conduction"), (type: "IceWaterConduction"),
        (type: "PhaseTransition"), (type: "IceSettling"), (type: "VirtualWaterTransfer"),
        (type: "WaterEmission", params: (volume_fraction: 1.0)), (type: "SphFluid"),
        (type: "WaterAbsorption"), (type: "DensityField"), (type: "MarchingCubes"), (type: "Diagnostics"),
    ],
)
"""


@pytest.fixture
def small_scene(tmp_path):
    def make(frames=20, outputs=('"particles_vtk"',), every=10, name="scene.ron"):
        return write_scene(
            tmp_path, SMALL.format(frames=frames, outputs=", ".join(outputs), every=every), name
        )

    return make


@pytest.fixture(scope="session")
def hair_dryer_plugin() -> str:
    """The Rust hair-dryer plugin: ICEMELT_HAIR_DRYER (the Rust test suite passes the one it
    built), else built here with cargo in release. A debug build loads as well: the plugin
    check compares the rustc and framework versions, not the profile."""
    env = os.environ.get("ICEMELT_HAIR_DRYER")
    if env:
        return env
    cargo = os.environ.get("CARGO", "cargo")
    r = subprocess.run(
        [cargo, "build", "--release", "--quiet", "-p", "icemelt-plugin-hair-dryer"],
        cwd=REPO, capture_output=True, text=True,
    )
    assert r.returncode == 0, r.stderr
    return str(REPO / "target" / "release" / "libicemelt_plugin_hair_dryer.so")
