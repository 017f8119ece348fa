"""Procedural airways: reproducible, varied, watertight, anatomically plausible, non-intersecting."""
from __future__ import annotations

import argparse
import hashlib
import itertools

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gabl_core.airway import stats
from gabl_core.airway.procedural import generate_airway, load_generated, main_generate, merge_conf
from gabl_core.errors import GablError

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def airways():
    return {s: generate_airway(s) for s in SEEDS}


def _hash(mesh) -> str:
    return hashlib.sha256(mesh.vertices.tobytes() + mesh.faces.tobytes()).hexdigest()


def test_reproducible_by_seed(airways):
    mesh, tree = generate_airway(1)
    assert _hash(mesh) == _hash(airways[1][0])
    np.testing.assert_array_equal(tree.points, airways[1][1].points)


def test_varied_by_seed(airways):
    hashes = {_hash(m) for m, _ in airways.values()}
    assert len(hashes) == len(SEEDS)
    lengths = [stats.tree_summary(t)["trachea_length_mm"] for _, t in airways.values()]
    assert np.ptp(lengths) > 1.0


@pytest.mark.parametrize("seed", SEEDS)
def test_mesh_watertight_one_component_small(airways, seed):
    mesh, _ = airways[seed]
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.body_count == 1
    assert mesh.volume > 0
    assert len(mesh.faces) <= 150_000


@pytest.mark.parametrize("seed", SEEDS)
def test_anatomy(airways, seed):
    _, tree = airways[seed]
    s = stats.tree_summary(tree)
    assert 90.0 <= s["trachea_length_mm"] <= 130.0
    assert 14.0 <= s["trachea_diameter_mm"] <= 22.0
    assert s["max_generation"] >= 6
    # Right main bronchus: steeper (smaller angle from the tracheal axis), shorter and wider.
    assert s["right_main_angle_deg"] < s["left_main_angle_deg"]
    assert s["right_main_length_mm"] < s["left_main_length_mm"]
    assert s["right_main_diameter_mm"] > s["left_main_diameter_mm"]
    # RAS: the right main bronchus goes to -x, the trachea runs down -z.
    by_name = {b.name: b for b in tree.branches if b.name}
    assert tree.points[by_name["right main bronchus"].nodes[-1], 0] < tree.points[by_name["left main bronchus"].nodes[-1], 0]
    assert tree.points[by_name["trachea"].nodes[-1], 2] < tree.points[tree.root, 2] - 80
    for name in ("right upper lobe bronchus", "bronchus intermedius", "left upper lobe bronchus", "left lower lobe bronchus"):
        assert name in by_name
    # Diameters shrink with generation and stay near Horsfield's (generations 0..6).
    recs = stats.branch_records(tree)
    means = [np.mean(v) for v in stats.per_generation(recs, "diameter_mm", 6)]
    assert all(a > b for a, b in zip(means, means[1:]))
    np.testing.assert_allclose(means[1:], merge_conf(None)["horsfield_diameter_mm"][1:7], rtol=0.2)


def test_tree_structure(airways):
    _, tree = airways[0]
    g = tree.digraph()
    import networkx as nx
    assert nx.is_arborescence(g)
    assert tree.edges[:, 0].tolist().count(tree.root) == 1 and tree.root not in tree.edges[:, 1]
    step = np.linalg.norm(tree.points[tree.edges[:, 0]] - tree.points[tree.edges[:, 1]], axis=1)
    assert step.max() <= 1.0
    for b in tree.branches:  # every non-tip branch splits in two
        kids = [c for c in tree.branches if c.parent == b.id]
        assert len(kids) in (0, 2)
        assert np.all(tree.node_branch[b.nodes] == b.id)


@pytest.mark.parametrize("seed", SEEDS)
def test_no_intersections(airways, seed):
    """Branches that share no node are further apart than the sum of their radii (tubes disjoint)."""
    _, tree = airways[seed]
    parent = tree.parent_of()
    pts = {b.id: tree.points[([parent[b.nodes[0]]] if parent[b.nodes[0]] >= 0 else []) + b.nodes] for b in tree.branches}
    radius = {b.id: float(np.median(tree.radii[b.nodes])) for b in tree.branches}
    parent_of = {b.id: b.parent for b in tree.branches}
    kd = {k: cKDTree(v) for k, v in pts.items()}
    checked = 0
    for a, b in itertools.combinations(pts, 2):
        adjacent = parent_of[a] == b or parent_of[b] == a or parent_of[a] == parent_of[b]
        if adjacent:
            continue
        d = kd[a].query(pts[b])[0].min()
        assert d > radius[a] + radius[b], f"branches {a} and {b} intersect ({d:.2f} mm apart)"
        checked += 1
    assert checked > 100


def test_centerline_inside_mesh(airways):
    mesh, tree = airways[2]
    idx = np.random.default_rng(0).choice(len(tree.points), 200, replace=False)
    idx = np.union1d(idx, [tree.root, *tree.tips()])
    assert mesh.contains(tree.points[idx]).all()


def test_generate_cli_writes_folder_and_refuses_overwrite(tmp_path):
    out = tmp_path / "patient"
    args = argparse.Namespace(seed=4, out=str(out), overwrite=False, generations=3)
    assert main_generate(args) == 0
    mesh, tree, meta = load_generated(out)
    assert meta["seed"] == 4 and meta["conf"]["max_generation"] == 3 and meta["frame"] == "RAS"
    assert mesh.is_watertight and tree.max_generation() == 3
    from gabl_core.prior.bundle import mesh_sha256
    assert meta["sha256"] == mesh_sha256(mesh.vertices, mesh.faces)  # the file is the mesh that was hashed
    assert not list(tmp_path.glob(".*partial*"))
    with pytest.raises(GablError, match="--overwrite"):
        main_generate(args)
    args.overwrite = True
    assert main_generate(args) == 0


def test_bad_inputs(tmp_path):
    with pytest.raises(GablError, match="unknown procedural airway setting"):
        generate_airway(0, {"max_generations": 3})
    with pytest.raises(GablError, match="not a generated airway folder"):
        load_generated(tmp_path)
    with pytest.raises(GablError, match="--generations"):
        main_generate(argparse.Namespace(seed=0, out=str(tmp_path / "x"), overwrite=False, generations=0))


def test_bench_runs_generator_half(capsys):
    import json

    from gabl_core.airway.bench import main
    assert main(["--seeds", "2", "--no-real", "--generations", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["watertight"] == 2
    m, sd, n = out["procedural"]["diameter g2 mm"]
    assert n >= 4 and 6.0 < m < 11.0


@pytest.fixture(scope="module")
def ct_airway():
    return generate_airway(2, {"max_generation": 4, "surface": {"kind": "ct"}})


def test_ct_surface_is_the_same_tree_as_a_segmentation_shows_it(ct_airway):
    mesh, tree = ct_airway
    smooth, smooth_tree = generate_airway(2, {"max_generation": 4})
    np.testing.assert_array_equal(tree.points, smooth_tree.points)  # one seed, one tree, either surface
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.body_count == 1 and mesh.volume > 0
    idx = np.union1d(np.random.default_rng(0).choice(len(tree.points), 200, replace=False),
                     [tree.root, *tree.tips()])
    assert mesh.contains(tree.points[idx]).all()
    # The wall: near the exact tubes' (within the noise's reach plus a voxel), but not on them.
    dist, node = cKDTree(tree.points).query(mesh.vertices, k=8)
    d_wall = np.abs((dist - tree.radii[node]).min(1))  # to the nearest tube's wall (nodes every 0.75 mm)
    sc = merge_conf(None)["surface"]
    reach = 2 * sc["wall_noise"][1] * tree.radii.max() + sc["voxel_mm"][1]
    assert np.percentile(d_wall, 99) < reach
    assert np.median(d_wall) > 0.15  # the exact tubes: 0.03 mm
    # Marching cubes on a voxel grid: vertices sit on grid edges, so most coordinates repeat.
    assert len(np.unique(np.round(mesh.vertices[:, 2], 3))) < 0.5 * len(mesh.vertices)


def test_ct_surface_reproducible_and_checked(ct_airway, tmp_path):
    mesh, _ = generate_airway(2, {"max_generation": 4, "surface": {"kind": "ct"}})
    assert _hash(mesh) == _hash(ct_airway[0])
    with pytest.raises(GablError, match="unknown procedural airway surface 'voxel'.*union, ct"):
        generate_airway(0, {"max_generation": 2, "surface": {"kind": "voxel"}})
    out = tmp_path / "ct"
    args = argparse.Namespace(seed=2, out=str(out), overwrite=False, generations=4, surface="ct")
    assert main_generate(args) == 0
    saved, _, meta = load_generated(out)
    assert meta["conf"]["surface"]["kind"] == "ct"
    from gabl_core.prior.bundle import mesh_sha256
    assert meta["sha256"] == mesh_sha256(saved.vertices, saved.faces) == mesh_sha256(mesh.vertices, mesh.faces)


def test_ct_surface_keeps_thin_deep_branches_and_a_flat_top():
    """Generation 8 (radii near a voxel): no branch is cut off, every tip is inside; the top of the
    trachea is cut flat just above the root, as in the smooth airway (not a dome)."""
    mesh, tree = generate_airway(56001, {"max_generation": 8, "surface": {"kind": "ct"}})
    smooth, _ = generate_airway(56001, {"max_generation": 8})
    assert mesh.is_watertight and mesh.body_count == 1
    tips = tree.tips()
    assert len(tips) > 150
    assert mesh.contains(tree.points[np.random.default_rng(0).choice(tips, 12, replace=False)]).all()
    # the trachea runs down -z from the root: nothing far above the smooth airway's flat cap
    assert mesh.vertices[:, 2].max() < smooth.vertices[:, 2].max() + 1.0
    # voxels as coarse as a thin branch: the lumen core (at least a voxel wide) still holds every
    # centreline point (without it, 37 points of this tree fall outside and generation refuses)
    coarse, _ = generate_airway(56001, {"max_generation": 8, "surface": {"kind": "ct", "voxel_mm": [1.2, 1.2]}})
    assert coarse.is_watertight and coarse.body_count == 1


def test_size_scale_scales_the_whole_patient_and_leaves_the_default_seed_as_it_was(airways, tmp_path):
    """size_scale draws one factor per patient from its own stream: the tree and mesh are the unscaled ones
    times it about the trachea top; [1, 1] (the default) is the airway every seed always gave."""
    mesh, tree = airways[1]
    big, big_tree = generate_airway(1, {"size_scale": [1.25, 1.25]})
    top, big_top = tree.points[tree.root], big_tree.points[big_tree.root]
    np.testing.assert_array_equal(top, big_top)
    ends = lambda t: np.array([t.points[b.nodes[-1]] for b in t.branches])   # noqa: E731 (nodes resample 0.75 mm)
    assert len(big_tree.branches) == len(tree.branches)
    np.testing.assert_allclose(ends(big_tree) - big_top, 1.25 * (ends(tree) - top), atol=1e-6)
    np.testing.assert_allclose([big_tree.radii[b.nodes[0]] for b in big_tree.branches],
                               [1.25 * tree.radii[b.nodes[0]] for b in tree.branches])
    assert big.volume == pytest.approx(1.25 ** 3 * mesh.volume, rel=0.02)
    assert _hash(generate_airway(1, {"size_scale": [1.0, 1.0]})[0]) == _hash(mesh)
    drawn = [generate_airway(s, {"max_generation": 2, "size_scale": [0.8, 1.3]})[1].radii[0] /
             generate_airway(s, {"max_generation": 2})[1].radii[0] for s in range(4)]
    assert all(0.8 <= k <= 1.3 for k in drawn) and np.ptp(drawn) > 0.05
    with pytest.raises(GablError, match="size_scale 1.2, 0.9 is not a range"):
        generate_airway(0, {"max_generation": 2, "size_scale": [1.2, 0.9]})
    # the CLI: recorded in meta.json; a bad range is a usage error before anything is written
    from gabl_core.cli import main
    out = tmp_path / "big"
    assert main(["airway", "generate", "--seed", "1", "--generations", "2", "--size-scale", "1.1,1.2",
                 "--out", str(out)]) == 0
    assert load_generated(out)[2]["conf"]["size_scale"] == [1.1, 1.2]
    for bad in ("0,1", "1.3,1.1", "x", "1,2,3"):
        with pytest.raises(SystemExit):
            main(["airway", "generate", "--seed", "1", "--size-scale", bad, "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()
