"""compare and study from Python: the CLI's reports, and their results as Python objects."""

import json

import numpy as np
import pytest

import icemelt


def test_compare_runs_every_scene_and_returns_every_side(small_scene, tmp_path, repo):
    a = small_scene(frames=15, outputs=(), name="a.ron")
    # The same scene in warmer and in still warmer air: three sides, in the order given.
    b = tmp_path / "b.ron"
    b.write_text(a.read_text().replace('name: "small"', 'name: "small_b"').replace("air: (temperature: 303.15", "air: (temperature: 313.15"))
    c = tmp_path / "c.ron"
    c.write_text(a.read_text().replace('name: "small"', 'name: "small_c"').replace("air: (temperature: 303.15", "air: (temperature: 323.15"))
    cmp = icemelt.compare(a, b, c, out=tmp_path / "cmp", threads=2)
    assert [x["scene"] for x in cmp.sides] == ["small", "small_b", "small_c"]
    assert cmp.a is cmp.sides[0] and cmp.b is cmp.sides[1] and cmp.side("C") is cmp.sides[2]
    assert (tmp_path / "cmp" / "compare.md").is_file() and (tmp_path / "cmp" / "compare.png").is_file()
    on_disk = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert [x["physics"] for x in on_disk["sides"]] == [x["physics"] for x in cmp.sides]
    assert len(cmp.a["series"]) == 16 and {x["seed"] for x in cmp.sides} == {3}
    # Warmer air melts more: the heat absorbed grows from A to C.
    heat = [x["physics"]["energy_absorbed_j"] for x in cmp.sides]
    assert heat[0] < heat[1] < heat[2], heat
    keys = [k for k, v in cmp.a["series"][-1].items() if isinstance(v, (int, float))]
    assert keys, cmp.a["series"][-1]
    assert cmp.series("c", keys[0]).shape == (16,)
    with pytest.raises(KeyError, match="3 sides"):
        cmp.side("d")
    with pytest.raises(ValueError, match="at least 2 scenes"):
        icemelt.compare(a, out=tmp_path / "one")


def test_a_study_returns_its_points_with_error_time_and_the_pareto_front(repo, tmp_path):
    scene = repo / "configs" / "studies" / "references" / "cube_in_air.ron"
    s = tmp_path / "tiny.ron"
    s.write_text(
        f'(name: "tiny", scene: "{scene}", metric: CubeInAir, frames: Some(20),\n'
        '  knobs: [(name: "cell", key: "stages.Voxelize.cell", values: ["Size(0.005)", "Size(0.004)"])])'
    )
    r = icemelt.study(s, out=tmp_path / "study", threads=2)
    assert r.name == "tiny" and r.out == tmp_path / "study"
    assert [p["values"]["cell"] for p in r.points] == ["Size(0.005)", "Size(0.004)"]
    t = r.table()
    assert np.all(np.isfinite(t["error"])) and np.all(t["ms_per_frame"] > 0)
    assert 1 <= len(r.pareto()) <= 2
    on_disk = json.loads((tmp_path / "study" / "study.json").read_text())
    assert [x["error"] for x in on_disk["results"]] == list(t["error"])
    with pytest.raises(icemelt.InputError, match="--shard 3/2"):
        icemelt.study(s, out=tmp_path / "s2", shard="3/2")
