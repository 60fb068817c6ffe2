"""The native (C) graph step against the torch path: the same graphs, step by step.

The rule tests of test_memory.py run on both backends; here long random episodes exercise every
rule and option together, with resets and inactive envs mid-batch. Object features are
quantised (+-0.25 entries of 16-dim vectors, scaled by powers of two) so that every cosine is a
multiple of 1/16 and exact in any summation order: the two backends must then agree bit for bit
-- events, every state tensor, every counter.
"""

from __future__ import annotations

import dataclasses
import os

import pytest
import torch

from tsgm.memory import GraphBuilder, GraphEvent, GraphState, Stat, native

DI, DO = 24, 16


class Episodes:
    """Random walks over a ring of places; each place has a few objects (shared with the next
    place), seen with sign flips (0-1 flips: cosine >= 0.875, a match; 2-3: 0.75 / 0.625, not),
    sometimes with a wrong category, scores on a coarse grid (ties)."""

    def __init__(self, num_envs: int, seed: int, num_places: int = 12, num_objects: int = 30,
                 slots: int = 10) -> None:
        self.g = torch.Generator().manual_seed(seed)
        self.B, self.slots = num_envs, slots
        self.places = torch.randn(num_places, DI, generator=self.g)
        self.objects = (torch.randint(0, 2, (num_objects, DO), generator=self.g) * 2 - 1) * 0.25
        self.categories = torch.randint(0, 5, (num_objects,), generator=self.g)
        # objects of place p: a block, overlapping the next place's
        self.place_objects = [torch.arange(3 * p, 3 * p + 5) % num_objects
                              for p in range(num_places)]
        self.at = torch.randint(0, num_places, (num_envs,), generator=self.g)

    def _rand(self, *shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=self.g)

    def step(self) -> tuple[torch.Tensor, ...]:
        B, K, P = self.B, self.slots, len(self.places)
        move = torch.randint(-1, 2, (B,), generator=self.g)
        jump = self._rand(B) < 0.05
        self.at = torch.where(jump, torch.randint(0, P, (B,), generator=self.g),
                              (self.at + move) % P)
        noise = self._rand(B, 1) * 0.9  # from a near-copy of the place to a new-looking view
        img = self.places[self.at] + noise * torch.randn(B, DI, generator=self.g)
        feats = torch.zeros(B, K, DO)
        cats = torch.zeros(B, K, dtype=torch.long)
        scores = torch.zeros(B, K)
        mask = torch.zeros(B, K, dtype=torch.bool)
        for b in range(B):
            visible = [o for o in self.place_objects[int(self.at[b])].tolist()
                       if self._rand(1) < 0.8]
            # a few random other objects (elsewhere in the graph: never matched through O_l)
            visible += torch.randint(0, len(self.objects), (2,), generator=self.g).tolist()
            cols = torch.randperm(K, generator=self.g)[: len(visible)]  # padding anywhere
            for o, k in zip(visible, cols.tolist(), strict=False):
                x = self.objects[o].clone()
                flips = torch.randint(0, 4, (1,), generator=self.g)
                x[torch.randperm(DO, generator=self.g)[: int(flips)]] *= -1
                feats[b, k] = x * 2.0 ** int(torch.randint(-2, 3, (1,), generator=self.g))
                wrong = self._rand(1) < 0.1
                cats[b, k] = (self.categories[o] + 1) % 5 if wrong else self.categories[o]
                scores[b, k] = torch.randint(1, 9, (1,), generator=self.g) / 8
                mask[b, k] = True
        return img, feats, cats, scores, mask


CONFIGS = {
    "defaults": {},
    "co_memory": {"co_mode": "memory"},
    "empty_co_passes": {"empty_co_passes": True, "co_threshold": 0.3},
    "hops0": {"neighbor_hops": 0},
    "few_neighbours": {"max_neighbor_nodes": 1},
    "literal": {"connect_matched_objects": False, "relocalize_updates_current": False,
                "relocalize_feature_update": "always"},
    "never_update": {"relocalize_feature_update": "never", "num_candidates": 1},
    "drop_full": {"max_image_nodes": 7, "max_object_nodes": 15, "max_objects_per_node": 4},
    "lru_full": {"max_image_nodes": 7, "max_object_nodes": 15, "max_objects_per_node": 4,
                 "capacity_policy": "replace_lru"},
    # fewer object slots than detections in one step: the LRU ranks are clamped
    "lru_tiny_objects": {"max_image_nodes": 5, "max_object_nodes": 3,
                         "capacity_policy": "replace_lru", "image_threshold": 0.6},
}
# counters each capacity configuration must have moved (else it tests nothing of its policy)
EXERCISED = {
    "drop_full": (Stat.DROPPED_DETECTIONS, Stat.DROPPED_IMAGE_NODES, Stat.DROPPED_OBJECT_NODES),
    "lru_full": (Stat.DROPPED_DETECTIONS, Stat.EVICTED_IMAGE_NODES, Stat.EVICTED_OBJECT_NODES),
    "lru_tiny_objects": (Stat.EVICTED_IMAGE_NODES, Stat.EVICTED_OBJECT_NODES),
    "never_update": (Stat.TRUNCATED_CANDIDATES,),
    "few_neighbours": (Stat.TRUNCATED_NEIGHBORS,),
}


def make(backend: str, num_envs: int, **kw) -> GraphBuilder:
    kw = {"max_image_nodes": 40, "max_object_nodes": 120, "max_objects_per_node": 8} | kw
    return GraphBuilder(num_envs, image_dim=DI, object_dim=DO, backend=backend, **kw)


def assert_same_state(a: GraphState, b: GraphState, where: str) -> None:
    for f in dataclasses.fields(GraphState):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert torch.equal(x, y), f"{where}: state.{f.name} differs"


@pytest.mark.parametrize("name", list(CONFIGS))
def test_native_step_gives_the_torch_graphs(name):
    B, T = 5, 80
    ref, nat = make("torch", B, **CONFIGS[name]), make("native", B, **CONFIGS[name])
    assert nat.uses_native() and not ref.uses_native()
    episodes = Episodes(B, seed=len(name))
    g = torch.Generator().manual_seed(1)
    seen_events: set[int] = set()
    counters = torch.zeros(len(Stat), dtype=torch.long)
    for t in range(T):
        inputs = episodes.step()
        active = None if t % 3 else torch.rand(B, generator=g) < 0.7
        e_ref = ref.update(*inputs, active=active)
        e_nat = nat.update(*inputs, active=active)
        assert torch.equal(e_ref, e_nat), f"step {t}: events {e_ref} != {e_nat}"
        assert_same_state(ref.state, nat.state, f"{name}, step {t}")
        seen_events |= set(e_ref.tolist())
        if t % 25 == 24:  # some envs start a new episode mid-batch
            done = torch.rand(B, generator=g) < 0.5
            counters += ref.state.stats.sum(0)
            ref.reset(done)
            nat.reset(done)
    # the episodes exercise the rules they are meant to (not a run of identical no-ops)
    assert {GraphEvent.NEW_NODE, GraphEvent.LOCALIZED, GraphEvent.STAY} <= seen_events
    assert int(ref.state.num_object_nodes.sum()) > 0
    counters += ref.state.stats.sum(0)
    for stat in EXERCISED.get(name, ()):
        assert counters[stat] > 0, f"{name}: {stat.name} never happened"


def test_native_step_on_real_valued_features_matches_up_to_rounding():
    """Unquantised features: cosines differ in the last bits only; with no cosine within 1e-4
    of a threshold (checked), the graphs are the same and the features equal to 1e-6."""
    B = 4
    ref, nat = make("torch", B), make("native", B)
    g = torch.Generator().manual_seed(3)
    places = torch.randn(8, DI, generator=g)
    objs = torch.nn.functional.normalize(torch.randn(20, DO, generator=g), dim=-1)
    for _ in range(60):
        at = torch.randint(0, 8, (B,), generator=g)
        img = places[at] + 0.6 * torch.rand(B, 1, generator=g) * torch.randn(B, DI, generator=g)
        ids = (at[:, None] * 2 + torch.arange(6)) % 20
        feats = objs[ids] + 0.15 * torch.randn(B, 6, DO, generator=g)
        cos = torch.nn.functional.normalize(feats, dim=-1) @ objs.T
        assert (cos - 0.8).abs().min() > 1e-4, "pick another seed: a cosine is at the threshold"
        cats = ids % 3
        scores, mask = torch.rand(B, 6, generator=g), torch.ones(B, 6, dtype=torch.bool)
        assert torch.equal(ref.update(img, feats, cats, scores, mask),
                           nat.update(img, feats, cats, scores, mask))
    for f in dataclasses.fields(GraphState):
        x, y = getattr(ref.state, f.name), getattr(nat.state, f.name)
        if x.is_floating_point():
            torch.testing.assert_close(x, y, rtol=0, atol=1e-6)
        else:
            assert torch.equal(x, y), f.name


@pytest.mark.parametrize("num_candidates", [8, 1])  # 1: the tie is at the candidate bound
def test_native_ties_in_image_similarity_go_to_the_lower_node(num_candidates):
    """torch.topk leaves the order of equal similarities unspecified; the C step documents the
    lower node index (here 1 and 2 hold the same feature and the same object)."""
    for first, second in ((1, 2), (2, 1)):  # the tie wins by index, not by creation order
        gb = GraphBuilder(1, max_image_nodes=6, max_object_nodes=10, image_dim=DI, object_dim=DO,
                          backend="native",
                          num_candidates=num_candidates)
        o = torch.zeros(DO)
        o[0] = 1.0
        dets = (o[None, None], torch.zeros(1, 1, dtype=torch.long), torch.ones(1, 1),
                torch.ones(1, 1, dtype=torch.bool))
        gb.update(torch.eye(DI)[3][None], *dets)  # node 0, far from the others
        state = gb.state.clone()
        for slot in (first, second):
            state.image_features[0, slot] = torch.eye(DI)[0]
            state.image_mask[0, slot] = True
            state.image_created[0, slot] = state.image_last_visit[0, slot] = slot
            state.node_objects[0, slot, 0] = 0
        gb.state = state
        assert gb.update(torch.eye(DI)[0][None], *dets).tolist() == [GraphEvent.LOCALIZED]
        assert gb.state.current_node.tolist() == [1]


def test_auto_uses_the_native_step_on_cpu_float32():
    """CI installs a C compiler: the default backend must be the native one there."""
    ok, why = native.available()
    assert ok, why
    assert GraphBuilder(2, image_dim=DI, object_dim=DO).uses_native()
    assert not GraphBuilder(2, image_dim=DI, object_dim=DO, dtype=torch.float64).uses_native()


def test_backend_errors_name_the_problem():
    with pytest.raises(ValueError, match="backend must be one of .*'nativ'"):
        GraphBuilder(1, backend="nativ")
    gb = GraphBuilder(1, image_dim=DI, object_dim=DO, backend="native", dtype=torch.float64)
    with pytest.raises(RuntimeError, match=r"state\.image_features is torch\.float64"):
        gb.update(torch.randn(1, DI), torch.randn(1, 2, DO), torch.zeros(1, 2, dtype=torch.long),
                  torch.rand(1, 2), torch.ones(1, 2, dtype=torch.bool))
    state = GraphBuilder(2, image_dim=DI, object_dim=DO).state
    gb = GraphBuilder(1, image_dim=DI, object_dim=DO, backend="native")
    gb.state = state[1:]  # slicing the env dim keeps it contiguous
    assert gb.uses_native()
    column_major = state.image_features[:1].transpose(1, 2).contiguous().transpose(1, 2)
    gb.state = dataclasses.replace(state[:1], image_features=column_major)
    with pytest.raises(RuntimeError, match=r"state\.image_features is not contiguous"):
        gb.uses_native()


def test_a_state_with_out_of_range_ids_is_refused():
    gb = GraphBuilder(2, max_image_nodes=6, max_object_nodes=10, image_dim=DI, object_dim=DO)
    bad = gb.state.clone()
    bad.node_objects[1, 0, 0] = 10
    with pytest.raises(ValueError, match=r"state\.node_objects holds ids in \[-1, 10\], "
                                         r"outside \[-1, 10\)"):
        gb.state = bad
    bad = gb.state.clone()
    bad.current_node[0] = -2
    with pytest.raises(ValueError, match=r"state\.current_node .* outside \[-1, 6\)"):
        gb.state = bad


def test_without_a_compiler_auto_warns_and_runs_the_torch_path(monkeypatch, tmp_path):
    monkeypatch.setenv("TSGM_NATIVE", "compile")  # not the step built at install
    monkeypatch.setenv("CC", "no-such-compiler-tsgm")
    monkeypatch.setenv("TSGM_NATIVE_CACHE", str(tmp_path))
    native.forget_library()
    try:
        ok, why = native.available()
        assert not ok and "no-such-compiler-tsgm" in why and "not on PATH" in why
        gb = GraphBuilder(1, image_dim=DI, object_dim=DO)
        with pytest.warns(RuntimeWarning, match="native graph step is unavailable"):
            assert not gb.uses_native()
        events = gb.update(torch.randn(1, DI), torch.randn(1, 2, DO),
                           torch.zeros(1, 2, dtype=torch.long), torch.rand(1, 2),
                           torch.ones(1, 2, dtype=torch.bool))
        assert events.tolist() == [GraphEvent.NEW_NODE]
        with pytest.raises(RuntimeError, match="no C compiler"):
            GraphBuilder(1, image_dim=DI, object_dim=DO, backend="native").uses_native()
    finally:
        native.forget_library()


def test_a_failing_compile_is_reported_with_the_compiler_output(monkeypatch, tmp_path):
    script = tmp_path / "badcc"
    calls = tmp_path / "calls"
    script.write_text(f"#!/bin/sh\necho x >> {calls}\necho 'bad-cc 1.0'\n"
                      "echo 'error: the compiler refused' >&2\nexit 1\n")
    script.chmod(0o755)
    monkeypatch.setenv("TSGM_NATIVE", "compile")
    monkeypatch.setenv("CC", str(script))
    monkeypatch.setenv("TSGM_NATIVE_CACHE", str(tmp_path / "cache"))
    native.forget_library()
    try:
        with pytest.raises(native.NativeUnavailable, match="(?s)failed.*the compiler refused"):
            native.library()
        assert not list((tmp_path / "cache").iterdir()), "no partial library is left behind"
        runs = len(calls.read_text().splitlines())  # --version, then the compile
        with pytest.raises(native.NativeUnavailable, match="the compiler refused"):
            native.library()  # the failure is remembered: nothing is run again
        assert len(calls.read_text().splitlines()) == runs == 2
    finally:
        native.forget_library()


def test_compiled_library_is_cached_on_disk(monkeypatch, tmp_path):
    monkeypatch.setenv("TSGM_NATIVE", "compile")
    monkeypatch.setenv("TSGM_NATIVE_CACHE", str(tmp_path))
    native.forget_library()
    try:
        native.library()
        (lib,) = tmp_path.glob("graph_step-*.so")
        mtime = lib.stat().st_mtime_ns
        native.forget_library()
        native.library()
        assert lib.stat().st_mtime_ns == mtime, "a second process reuses the compiled library"
    finally:
        native.forget_library()


def test_the_struct_layout_is_checked_on_load(monkeypatch):
    """The C side reports sizeof / offsetof of its structs; a ctypes mirror that differs (a
    field added on one side only) makes the library unusable, naming the field."""
    lib = native.library()
    native.check_layout(lib, "lib")  # the real mirror agrees
    layout = native.ctypes_layout()
    assert layout[0] == ("sizeof(Config)", 120)  # 7 int64, 2 float, 1 double, 10 int32/int64
    assert dict(layout)["offsetof(Config, tau_i)"] == 56  # after the seven int64
    assert dict(layout)["sizeof(State)"] == 14 * 8  # fourteen pointers
    shifted = [(w, v + 4) if w == "offsetof(Config, tau_o)" else (w, v) for w, v in layout]
    monkeypatch.setattr(native, "ctypes_layout", lambda: shifted)
    with pytest.raises(native.NativeUnavailable, match=r"offsetof\(Config, tau_o\) is 60 in C "
                       r"but 64 in the ctypes mirror"):
        native.check_layout(lib, "lib")
    monkeypatch.setattr(native, "ctypes_layout", lambda: layout[:-1])
    with pytest.raises(native.NativeUnavailable, match="23 layout values, the ctypes mirror 22"):
        native.check_layout(lib, "lib")


def test_the_step_built_at_install_is_used_unless_stale(monkeypatch, tmp_path):
    built = native.installed_library()
    if built is None:
        pytest.skip("this install built no extension (no compiler at install time)")
    native.forget_library()
    try:
        assert native.library_path() == built
        # an edited checkout (graph_step.c newer than the build) compiles its own
        newer = tmp_path / "graph_step.c"
        newer.write_bytes(native.SOURCE.read_bytes())
        edited = built.stat().st_mtime + native.STALE_SLACK_S + 1
        os.utime(newer, (edited, edited))
        monkeypatch.setattr(native, "SOURCE", newer)
        monkeypatch.setenv("TSGM_NATIVE_CACHE", str(tmp_path / "cache"))
        assert native.installed_library() is None
        native.forget_library()
        assert native.library_path().parent == tmp_path / "cache"
        monkeypatch.undo()
        monkeypatch.setenv("TSGM_NATIVE", "compile")  # forced: the runtime compile
        monkeypatch.setenv("TSGM_NATIVE_CACHE", str(tmp_path / "cache2"))
        native.forget_library()
        assert native.library_path().parent == tmp_path / "cache2"
    finally:
        monkeypatch.undo()
        native.forget_library()
