"""Unit tests of the VO's bookkeeping: config presets, keyframe graph rules, bounded buffers."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stvo.errors import InputError
from stvo.vo.dense.buffer import KeyframeWindow
from stvo.vo.spill import SpillStore
from stvo.vo.config import PRESET_DIR, PRESET_NAMES, VOConfig, load_preset, preset
from stvo.vo.dense.graph import FactorGraph, neighborhood_edges, proximity_edges


# -- config ------------------------------------------------------------------------------------
def test_presets_carry_droid_values():
    # DROID-SLAM 2022 release: demo.py defaults and evaluation_scripts/test_{tum,euroc,eth3d}.py
    d = preset("default")
    assert (d.filter_thresh, d.warmup, d.keyframe_thresh, d.frontend_thresh, d.frontend_window) == (2.4, 8, 4.0, 16.0, 25)
    assert (d.frontend_radius, d.frontend_nms, d.max_factors, d.iters1, d.iters2) == (2, 1, 48, 4, 2)
    t = preset("tum")
    assert (t.filter_thresh, t.warmup, t.keyframe_thresh, t.frontend_thresh, t.frontend_window, t.beta) == (1.75, 12, 2.25, 12.0, 25, 0.6)
    e = preset("euroc")
    assert (e.filter_thresh, e.warmup, e.keyframe_thresh, e.frontend_thresh, e.frontend_window, e.beta) == (2.4, 15, 3.5, 17.5, 20, 0.3)
    h = preset("eth3d")
    assert (h.filter_thresh, h.warmup, h.keyframe_thresh, h.frontend_thresh, h.frontend_window, h.beta) == (2.0, 8, 3.5, 16.0, 16, 0.5)
    assert set(PRESET_NAMES) == {"default", "tum", "euroc", "eth3d", "kitti", "demo", "droid", "fast", "sparse"}
    fa = preset("fast")
    assert fa.unique_inactive and fa.dis.reuse_tracked_flow and fa.final_ba_updates == d.final_ba_updates == 8
    dr = preset("droid")  # DROID's frontend behaviour spelled out (no final joint BA)
    assert not dr.unique_inactive and dr.readd_inactive and not dr.dis.reuse_tracked_flow
    assert dr.final_ba_updates == 0


def test_every_value_overridable_and_checked():
    cfg = preset("tum", warmup=10, dis__preset="fast")
    assert cfg.warmup == 10 and cfg.dis.preset == "fast" and cfg.filter_thresh == 1.75
    cfg2 = VOConfig.from_dict({"frontend_window": "16", "dis": {"robust": "cauchy"}, "stvo": {"weights": "x.pth"}})
    assert cfg2.frontend_window == 16 and cfg2.dis.robust == "cauchy" and cfg2.stvo.weights == "x.pth"
    assert VOConfig.from_dict(cfg2.to_dict()) == cfg2  # round trip through plain dicts (run.json)
    with pytest.raises(InputError, match="Key 'warmupp' not in 'VOConfig'"):
        VOConfig.from_dict({"warmupp": 3})
    with pytest.raises(InputError, match="warmup"):
        preset("default", warmup=1)
    with pytest.raises(InputError, match="'eight'.*could not be converted"):
        VOConfig.from_dict({"warmup": "eight"})
    with pytest.raises(InputError, match="unknown preset"):
        preset("nope")


def test_preset_files_are_yaml_over_the_defaults(tmp_path):
    # every shipped preset is a YAML file (stvo/vo/presets/ = configs/vo/); default/demo/kitti are DROID's demo
    # values; the presets for real video add the track refinement, demo and droid leave it off; kitti and
    # sparse choose the sparse frontend, the others the dense one
    assert all((PRESET_DIR / f"{n}.yaml").is_file() for n in PRESET_NAMES)
    assert preset("demo") == VOConfig() and not VOConfig().refine.enabled
    assert preset("default") == preset("kitti", frontend="dense") == VOConfig().override(refine__enabled=True)
    assert preset("kitti").frontend == preset("sparse").frontend == "sparse" and VOConfig().frontend == "dense"
    assert [n for n in PRESET_NAMES if preset(n).frontend == "sparse"] == ["kitti", "sparse"]
    with pytest.raises(InputError, match="frontend must be dense or sparse"):
        preset("default", frontend="fast")
    with pytest.raises(InputError, match="sparse needs"):
        preset("sparse", sparse__window=1)
    assert all(preset(n).refine.enabled for n in ("default", "kitti", "tum", "euroc", "eth3d"))
    assert not preset("droid").refine.enabled and not preset("fast").refine.enabled
    # a copied and edited file works as --preset PATH, with dotlist overrides on top
    mine = tmp_path / "mine.yaml"
    mine.write_text((PRESET_DIR / "tum.yaml").read_text() + "dis:\n  preset: fast\n")
    cfg = load_preset(str(mine), ["frontend_window=16", "dis.robust=huber"])
    assert cfg == preset("tum", frontend_window=16, dis__preset="fast", dis__robust="huber")
    with pytest.raises(InputError, match="expected KEY=VALUE"):
        load_preset("default", ["warmup"])
    with pytest.raises(InputError, match="ba_iter"):
        load_preset("default", ["ba_iter=3"])
    mine.write_text("warmup: [1, 2\n")
    with pytest.raises(InputError, match="mine.yaml"):
        load_preset(str(mine))


# -- graph -------------------------------------------------------------------------------------
def test_neighborhood_edges():
    ii, jj = neighborhood_edges(0, 5, 3)
    pairs = set(zip(ii.tolist(), jj.tolist()))
    expect = {(i, j) for i in range(5) for j in range(5) if i != j and abs(i - j) <= 3}
    assert pairs == expect


def _brute_proximity(d, t, src_lo, dst_lo, rad, nms, thresh, max_factors):
    """Independent re-statement of DROID's add_proximity_factors with explicit loops."""
    D = {}
    for i in range(src_lo, t):
        for j in range(dst_lo, t):
            v = d(i, j)
            D[(i, j)] = np.inf if (i - rad < j or v > 100) else v
    es = []
    for i in range(src_lo, t):
        for j in range(max(i - rad - 1, 0), i):
            es += [(i, j), (j, i)]
            D[(i, j)] = np.inf

    def supp(i, j):
        r = max(min(abs(i - j) - 2, nms), 0)
        for di in range(-nms, nms + 1):
            for dj in range(-nms, nms + 1):
                if abs(di) + abs(dj) <= r and (i + di, j + dj) in D:
                    D[(i + di, j + dj)] = np.inf

    for (i, j) in sorted(D, key=lambda k: (D[k], (k[0] - src_lo) * (t - dst_lo) + k[1] - dst_lo)):
        if D[(i, j)] > thresh:
            continue
        if len(es) > max_factors:
            break
        es += [(i, j), (j, i)]
        supp(i, j)
    return es


def test_proximity_edges_match_droid_rules():
    rng = np.random.default_rng(0)
    table = rng.uniform(0, 30, size=(20, 20))
    dist = lambda ii, jj: torch.from_numpy(table[ii.numpy(), jj.numpy()])  # noqa: E731
    for (t, src_lo, dst_lo, nms, max_f) in [(12, 7, 0, 1, 48), (20, 15, 0, 1, 48), (10, 0, 0, 2, 200), (20, 15, 0, 1, 16)]:
        ii, jj = proximity_edges(dist, t, src_lo, dst_lo, 2, nms, 16.0, max_f)
        got = list(zip(ii.tolist(), jj.tolist()))
        ref = _brute_proximity(lambda i, j: table[i, j], t, src_lo, dst_lo, 2, nms, 16.0, max_f)
        assert got == ref
        # forced radius-2 edges in both directions, for every source
        for i in range(src_lo, t):
            for j in range(max(i - 3, 0), i):
                assert (i, j) in got and (j, i) in got
        # every proximity edge obeys the threshold and stays outside the forced radius
        for (i, j) in got:
            if abs(i - j) > 3:
                assert table[max(i, j), min(i, j)] <= 16.0 or table[i, j] <= 16.0


def _state(n, h=2, w=3):
    return {"x": torch.arange(n, dtype=torch.float32)[:, None, None].expand(n, h, w).clone()}


def test_factor_graph_max_edges_oldest_dropped_to_inactive():
    g = FactorGraph(max_factors=6)
    ii, jj = g.filter_new(torch.tensor([0, 1, 1, 2, 0, 0]), torch.tensor([1, 0, 2, 1, 1, 0]))
    assert list(zip(ii.tolist(), jj.tolist())) == [(0, 1), (1, 0), (1, 2), (2, 1)]  # duplicates and self-loops gone
    g.add(ii, jj, _state(4), torch.zeros(4, 2, 3, 2))
    g.age = torch.tensor([5, 4, 3, 2])
    ii2, jj2 = g.filter_new(torch.tensor([2, 3, 3, 0]), torch.tensor([3, 2, 1, 1]))
    assert list(zip(ii2.tolist(), jj2.tolist())) == [(2, 3), (3, 2), (3, 1)]  # (0, 1) already active
    g.add(ii2, jj2, _state(3), torch.ones(3, 2, 3, 2))
    assert len(g) == 6
    # the one oldest edge (age 5: (0, 1)) became inactive with its target kept
    assert list(zip(g.ii_inac.tolist(), g.jj_inac.tolist())) == [(0, 1)]
    assert g.target_inac.shape == (1, 2, 3, 2)
    assert [(i, j) for i, j in zip(g.ii.tolist(), g.jj.tolist())] == [(1, 0), (1, 2), (2, 1), (2, 3), (3, 2), (3, 1)]
    assert g.state["x"][:, 0, 0].tolist() == [1, 2, 3, 0, 1, 2]


def test_factor_graph_remove_keyframe_and_shift():
    g = FactorGraph(max_factors=48)
    ii, jj = neighborhood_edges(0, 5, 1)
    g.add(ii, jj, _state(len(ii)), torch.zeros(len(ii), 2, 3, 2))
    g.remove_keyframe(2)  # edges touching 2 vanish, 3 -> 2, 4 -> 3
    pairs = set(zip(g.ii.tolist(), g.jj.tolist()))
    assert pairs == {(0, 1), (1, 0), (2, 3), (3, 2)}
    g.remove(g.ii == 0, store=True)
    g.shift(1)  # slot 0 archived: edges touching it dropped (active and inactive), indices - 1
    assert set(zip(g.ii.tolist(), g.jj.tolist())) == {(1, 2), (2, 1)}
    assert g.ii_inac.numel() == 0


# -- buffers -----------------------------------------------------------------------------------
def test_spill_store_bounded_ram_roundtrip(tmp_path):
    s = SpillStore(keep_in_ram=3)
    arrays = {k: {"a": np.full((4, 5), k, np.float32), "b": np.arange(k + 1)} for k in range(10)}
    for k, v in arrays.items():
        s.put(k, v)
    assert len(s) == 10 and s.spilled == 7 and len(s._ram) == 3
    for k in (0, 5, 9):
        got = s.get(k)
        assert np.array_equal(got["a"], arrays[k]["a"]) and np.array_equal(got["b"], arrays[k]["b"])
    popped = s.pop(2)
    assert np.array_equal(popped["a"], arrays[2]["a"]) and 2 not in s
    folder = s._dir
    s.close()
    assert len(s) == 0 and not __import__("os").path.exists(folder)


def test_spill_store_byte_budget_keeps_what_fits_and_spills_the_oldest():
    entry = 4 * 5 * 4 + 8  # bytes of one entry below: a (4, 5) float32 and one int64
    s = SpillStore(keep_in_ram=None, ram_bytes=3 * entry)
    arrays = {k: {"a": np.full((4, 5), k, np.float32), "b": np.array([k], np.int64)} for k in range(8)}
    for k in range(3):
        s.put(k, arrays[k])
    assert s.spilled == 0 and len(s._ram) == 3  # exactly the budget: all in RAM
    for k in range(3, 8):
        s.put(k, arrays[k])
    assert s.spilled == 5 and list(s._ram) == [5, 6, 7] and s._ram_nbytes == 3 * entry
    s.pop(6)  # a popped entry frees its bytes: the next one fits without spilling
    s.put(8, {"a": np.zeros((4, 5), np.float32), "b": np.array([8], np.int64)})
    assert s.spilled == 5 and list(s._ram) == [5, 7, 8]
    for k in (0, 4, 5, 7):
        assert np.array_equal(s.get(k)["a"], arrays[k]["a"]) and s.get(k)["b"][0] == k
    s.close()


def _age_out(g, ii, jj, target, weight):
    """Add edges (ii, jj) with the given target / weight values, then make them inactive."""
    ii, jj = g.filter_new(ii, jj)
    if ii.numel():
        g.add(ii, jj, {"s": torch.zeros(len(ii))}, torch.full((len(ii), 3, 4, 2), target), remove_oldest=False)
        g.weight = torch.full_like(g.target, weight)
        g.remove(torch.ones(len(g), dtype=torch.bool), store=True)
    return int(ii.numel())


@pytest.mark.parametrize("unique", [False, True])
def test_inactive_edges_unique_or_duplicated(unique):
    # DROID (unique=False) stores a re-added edge a second time; unique_inactive replaces it
    g = FactorGraph(max_factors=8, unique_inactive=unique)
    e = (torch.tensor([0, 1]), torch.tensor([1, 2]))
    assert _age_out(g, *e, target=1.0, weight=0.5) == 2
    assert _age_out(g, torch.tensor([0]), torch.tensor([1]), target=2.0, weight=0.9) == 1  # re-added
    pairs = list(zip(g.ii_inac.tolist(), g.jj_inac.tolist()))
    if unique:
        assert sorted(pairs) == [(0, 1), (1, 2)]
        k = pairs.index((0, 1))
        assert float(g.target_inac[k].min()) == 2.0 and float(g.weight_inac[k].min()) == pytest.approx(0.9)  # newest
    else:
        assert sorted(pairs) == [(0, 1), (0, 1), (1, 2)]


def test_readd_inactive_off_keeps_the_stored_measurement():
    g = FactorGraph(max_factors=8, readd_inactive=False)
    _age_out(g, torch.tensor([0]), torch.tensor([1]), target=1.0, weight=0.5)
    ii, jj = g.filter_new(torch.tensor([0, 1, 1]), torch.tensor([1, 0, 2]))
    assert list(zip(ii.tolist(), jj.tolist())) == [(1, 0), (1, 2)]  # (0, 1) exists as inactive


def test_keyframe_window_remove_pop_snapshot():
    K8 = torch.tensor([40.0, 40.0, 20.0, 15.0])
    w = KeyframeWindow(6, 3, 4, K8, torch.device("cpu"))
    for k in range(5):
        w.append(float(k), 10 * k, {"i": k}, np.zeros((24, 32, 3), np.uint8), disp=float(k + 1))
    assert w.n == 5 and torch.allclose(w.disps[:5, 0, 0], torch.tensor([1.0, 2, 3, 4, 5]))
    # the window owns the graph over its slots: removing / popping slots renumbers the edges
    ii, jj = torch.tensor([0, 1, 2, 3, 4]), torch.tensor([1, 2, 3, 4, 3])
    z = torch.zeros(5, 3, 4, 2)
    w.graph.add(ii, jj, {"s": torch.arange(5.0)}, z, remove_oldest=False)
    snap = w.snapshot()
    removed = w.remove(2)
    assert removed["frame_index"] == 20 and w.frame_index == [0, 10, 30, 40]
    assert w.graph.ii.tolist() == [0, 2, 3] and w.graph.jj.tolist() == [1, 3, 2]
    assert w.graph.state["s"].tolist() == [0.0, 3.0, 4.0]
    assert torch.allclose(w.disps[:4, 0, 0], torch.tensor([1.0, 2, 4, 5]))
    old = w.pop_oldest(2)
    assert [o["frame_index"] for o in old] == [0, 10] and w.frame_index == [30, 40]
    assert w.graph.ii.tolist() == [0, 1] and w.graph.jj.tolist() == [1, 0]
    assert torch.allclose(w.disps[:2, 0, 0], torch.tensor([4.0, 5]))
    w.disps[0] = float("nan")
    assert not w.is_finite()
    w.restore(snap)
    assert w.n == 5 and w.frame_index == [0, 10, 20, 30, 40] and w.is_finite()
    assert w.graph.ii.tolist() == [0, 1, 2, 3, 4] and w.graph.jj.tolist() == [1, 2, 3, 4, 3]
