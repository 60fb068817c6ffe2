"""Episode sets: committed files (hash, counts, validity), sampling rules, JSON round trip and
bad-file errors that name the file and field."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest

from tsgm.env.episodes import (
    DIFFICULTIES,
    EPISODES_DIR,
    EpisodeFileError,
    area_quotas,
    difficulty_of,
    file_sha256,
    generate_episode_set,
    load_episode_set,
    path_type_of,
    sample_episodes,
)
from tsgm.sim.house import generate_house
from tsgm.sim.splits import SPLITS

# The committed sets never change silently: regenerate on purpose (tsgm-episodes generate-all,
# after a GENERATOR_VERSION bump) and update these hashes in the same commit.
COMMITTED_SHA256 = {
    "test": "4c48720ba9be28d93f675c610a2fa1eac228b2a17e67c8736068982711410d50",
    "test_mini": "9cfb83fc173df5702e43b0bbf5fe0b474131780a781da1055e8cf5de46d31b97",
    "val": "2d692f7faf6697b84d82c7aceab29c93c94beadfeef5280449e9808714b0c04f",
    "val_mini": "38bd5910a8ee11bb2977f93179e94718c67ba5bf3f8256df63b02fa32dfd5eec",
    "test_300": "dbbd5ab2acda26c38a14b82fd44f84fd81268e82f52c8cbaadc82074b027f66e",
    "test_alias": "3ccc9279c6b817b0741fb797f746789c4b4132bad1f88041ee72b342f6890f0e",
    "val_alias": "1cfd7edcec23bd55d533ce5248adb52bafdb7b423d15cbd651cd5ccd01485caa",
    "test_alias_loop": "015a5139e588871d9d52d7424f87b3a51100537d6552f6396f0f5c2a716eb25b",
    "val_alias_loop": "f80ded9f144d6cc281347892fa1225b1aeb021c98e94f8f89b359abc8adcc092",
}


@pytest.fixture(scope="module")
def test_set():
    return load_episode_set(EPISODES_DIR / "test.json")


@pytest.mark.parametrize("name", sorted(COMMITTED_SHA256))
def test_committed_files_unchanged(name):
    assert file_sha256(EPISODES_DIR / f"{name}.json") == COMMITTED_SHA256[name]


def test_full_test_set_matches_the_paper_protocol(test_set):
    counts = Counter(e.difficulty for e in test_set.episodes)
    assert counts == {"easy": 1007, "medium": 1007, "hard": 1007}
    assert {e.house_seed for e in test_set.episodes} == set(SPLITS["test"])
    for e in test_set.episodes:
        assert difficulty_of(e.geodesic_distance) == e.difficulty
        assert e.path_type == path_type_of(
            e.geodesic_distance, e.euclidean_distance, e.start_heading, e.goal_heading
        )
        assert e.euclidean_distance <= e.geodesic_distance + 1e-3
    types = Counter(e.path_type for e in test_set.episodes)
    assert types["straight"] > 500 and types["curved"] > 500


def test_episodes_spread_over_houses_by_navigable_area(test_set):
    houses = [generate_house(s) for s in SPLITS["test"]]
    quotas = area_quotas([h.navgrid.navigable_area() for h in houses], 1007)
    for difficulty in DIFFICULTIES:
        per_house = Counter(e.house_seed for e in test_set.episodes if e.difficulty == difficulty)
        assert [per_house[h.seed] for h in houses] == quotas


def test_starts_and_goals_are_navigable_and_distances_true(test_set):
    houses = {s: generate_house(s) for s in SPLITS["test"]}
    starts = {s: [] for s in houses}
    for e in test_set.episodes:
        starts[e.house_seed].append(e)
    for seed, eps in starts.items():
        grid = houses[seed].navgrid
        assert grid.is_navigable(np.array([e.start_position for e in eps])).all()
        assert grid.is_navigable(np.array([e.goal_position for e in eps])).all()
    for e in test_set.episodes[::150]:  # recompute a sample of geodesics
        field = houses[e.house_seed].navgrid.geodesic_field(np.array(e.goal_position))
        assert field.distance(np.array(e.start_position)) == pytest.approx(
            e.geodesic_distance, abs=2e-3
        )


def test_minis_are_subsets():
    for mini, full, n in (("test_mini", "test", 10), ("val_mini", "val", 10),
                          ("test_300", "test", 100)):
        m = load_episode_set(EPISODES_DIR / f"{mini}.json")
        f = {e.episode_id: e for e in load_episode_set(EPISODES_DIR / f"{full}.json").episodes}
        assert len(m) == 3 * n and Counter(e.difficulty for e in m.episodes) == {
            "easy": n,
            "medium": n,
            "hard": n,
        }
        assert all(f[e.episode_id] == e for e in m.episodes)
        assert len({e.house_seed for e in m.episodes}) >= 10


def test_sampling_is_seeded_and_respects_difficulty():
    house = generate_house(3001)
    a = sample_episodes(house, 5, "hard", np.random.default_rng(7))
    b = sample_episodes(house, 5, "hard", np.random.default_rng(7))
    assert a == b
    assert all(5.0 <= e.geodesic_distance <= 10.0 for e in a)
    with pytest.raises(ValueError, match="unknown difficulty 'hardest'"):
        sample_episodes(house, 1, "hardest", np.random.default_rng(0))


def test_path_type_rule():
    assert path_type_of(5.0, 4.5, 0.0, math.radians(40)) == "straight"
    assert path_type_of(5.0, 4.0, 0.0, 0.0) == "curved"  # ratio 1.25 > 1.2
    assert path_type_of(5.0, 4.9, 0.0, math.radians(50)) == "curved"
    assert path_type_of(5.0, 4.9, math.radians(170), math.radians(-170)) == "straight"  # wrap


def test_round_trip(tmp_path, test_set):
    small = test_set.subset(3, "tiny")
    path = small.save(tmp_path / "tiny.json")
    again = load_episode_set(path)
    assert again.episodes == small.episodes and again.name == "tiny"


def _corrupt(tmp_path, mutate):
    doc = json.loads((EPISODES_DIR / "test_mini.json").read_text())
    mutate(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.update(schema_version=2), "schema_version: expected 1, got 2"),
        (lambda d: d.update(generator_version=999), "generator_version"),
    (lambda d: d.pop("geodesic_version"), "geodesic_version: distances computed with"),
        (lambda d: d["episodes"][3].pop("goal_position"), r"episodes\[3\].goal_position: missing"),
        (lambda d: d["episodes"][0].update(start_position=[1.0]), r"episodes\[0\].start_position"),
        (lambda d: d["episodes"][1].update(difficulty="insane"), r"episodes\[1\].difficulty"),
        (lambda d: d["episodes"][2].update(house_seed="3000"), r"episodes\[2\].house_seed"),
        (lambda d: d["episodes"][2].update(extra=1), r"episodes\[2\]: unknown field"),
        (lambda d: d.update(episodes=[]), "episodes: empty"),
        (lambda d: d["episodes"].append(d["episodes"][0]), "duplicate episode_id"),
        (lambda d: d.update(aliasing="extreme"), "aliasing: 'extreme' is not a house generator"),
    ],
)
def test_bad_files_name_file_and_field(tmp_path, mutate, message):
    path = _corrupt(tmp_path, mutate)
    with pytest.raises(EpisodeFileError, match=message) as err:
        load_episode_set(path)
    assert str(path) in str(err.value)


def test_truncated_and_missing_files(tmp_path):
    text = (EPISODES_DIR / "test_mini.json").read_text()
    path = tmp_path / "truncated.json"
    path.write_text(text[: len(text) // 2])
    with pytest.raises(EpisodeFileError, match="corrupt or truncated JSON at line"):
        load_episode_set(path)
    with pytest.raises(FileNotFoundError, match="nope.json"):
        load_episode_set(tmp_path / "nope.json")


def test_alias_sets_are_made_in_look_alike_houses_and_hold_their_geodesics():
    """test_alias / val_alias (issue 17): the test and val houses built with aliasing=high,
    every difficulty and both path types; val_alias re-derived against those houses (the
    stored geodesics are theirs, not the free plan's) and solved by the oracle."""
    from tsgm.env.episodes_cli import check_episode_set

    for name, split, n in (("test_alias", "test", 100), ("val_alias", "val", 30)):
        s = load_episode_set(EPISODES_DIR / f"{name}.json")
        assert s.aliasing == "high" and s.split == split and len(s) == 3 * n
        assert Counter(e.difficulty for e in s.episodes) == dict.fromkeys(DIFFICULTIES, n)
        assert {e.path_type for e in s.episodes} == {"straight", "curved"}
        assert s.house(s[0].house_seed).aliasing == "high"
    report = check_episode_set("val_alias")
    assert report["geodesic_mismatches"] == 0 and report["oracle_success"] == 1.0
    # the same episodes do not fit the free-plan houses of the same seeds
    s = load_episode_set(EPISODES_DIR / "val_alias.json")
    free = generate_house(s[0].house_seed)
    moved = [e for e in s.episodes[:20] if e.house_seed == free.seed]
    assert moved and any(abs(float(free.navgrid.geodesic_field(np.asarray(e.goal_position))
                                   .distance(np.asarray(e.start_position)))
                             - e.geodesic_distance) > 0.05 for e in moved)


def test_loop_sets_run_from_a_room_to_its_look_alike_twin():
    """test_alias_loop / val_alias_loop (issue 17's loop episodes): hard episodes whose start
    and goal lie in two different rooms of one type (not the corridor), in every house of the
    split, solved by the oracle; a house without twins is refused by name."""
    from tsgm.env.episodes_cli import check_episode_set

    for name, split, n in (("test_alias_loop", "test", 100), ("val_alias_loop", "val", 30)):
        s = load_episode_set(EPISODES_DIR / f"{name}.json")
        assert s.aliasing == "high" and s.split == split and len(s) == n
        assert {e.difficulty for e in s.episodes} == {"hard"}
        assert {e.house_seed for e in s.episodes} == set(SPLITS[split])
        houses = {h: s.house(h) for h in SPLITS[split]}
        for e in s.episodes:
            a = houses[e.house_seed].room_at(*e.start_position)
            b = houses[e.house_seed].room_at(*e.goal_position)
            assert a is not None and b is not None
            assert a.type == b.type != "corridor" and a.index != b.index, e.episode_id
    report = check_episode_set("val_alias_loop")
    assert report["geodesic_mismatches"] == 0 and report["oracle_success"] == 1.0
    free_plan = generate_house(2000)  # aliasing=none: one room of each type
    assert len({r.type for r in free_plan.rooms}) == len(free_plan.rooms)
    with pytest.raises(RuntimeError, match="house 2000: no two rooms of one type"):
        sample_episodes(free_plan, 1, "hard", np.random.default_rng(0), twin_rooms=True)


def test_the_aliasing_setting_round_trips_and_one_set_holds_one_setting(tmp_path):
    houses = [generate_house(2000, aliasing="rooms"), generate_house(2001, aliasing="rooms")]
    s = generate_episode_set(houses, 2, seed=0, name="tiny_alias", split="val")
    again = load_episode_set(s.save(tmp_path / "a.json"))
    assert again.aliasing == "rooms" and again.episodes == s.episodes
    assert again.subset(1, "tinier").aliasing == "rooms"
    assert "aliasing" not in json.loads((EPISODES_DIR / "val_mini.json").read_text())
    with pytest.raises(ValueError, match=r"different aliasing settings \['none', 'rooms'\]"):
        generate_episode_set([houses[0], generate_house(2002)], 2, seed=0, name="mixed")
