"""Image-goal episodes: sampling by difficulty, straight/curved labels, fixed JSON sets.

Difficulty by geodesic length (the paper, after ANS/VGM): easy [1.5, 3) m, medium [3, 5) m,
hard [5, 10] m. Path type (NRNS, which the paper's Table 2 uses): *straight* if
geodesic / euclidean <= 1.2 and the heading difference between the start pose and the goal pose
is <= 45 deg, else *curved*. Episodes of a set are spread over its houses in proportion to each
house's navigable area (the paper's appendix), with at most ``starts_per_goal`` starts sharing
a goal position. Headings are uniform, except that half of the goal headings are drawn within
45 deg of the start heading so that straight episodes are not rare.

File format (``schema_version`` 1)::

    {"schema_version": 1, "generator_version": <house generator>,
     "geodesic_version": <tsgm.sim.navgrid.GEODESIC_VERSION>, "name": "test",
     "split": "test", "agent_radius": 0.18, "nav_resolution": 0.05,
     "episodes": [{"episode_id": "test-00000", "house_seed": 3000,
                   "start_position": [x, y], "start_heading": rad,
                   "goal_position": [x, y], "goal_heading": rad,
                   "geodesic_distance": m, "euclidean_distance": m,
                   "difficulty": "easy", "path_type": "straight"}, ...]}
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from importlib.resources import files
from pathlib import Path

import numpy as np

from tsgm.sim import GENERATOR_VERSION
from tsgm.sim.house import ALIASING, House
from tsgm.sim.motion import wrap_angle
from tsgm.sim.navgrid import GEODESIC_VERSION

SCHEMA_VERSION = 1
DIFFICULTIES: dict[str, tuple[float, float]] = {
    "easy": (1.5, 3.0),
    "medium": (3.0, 5.0),
    "hard": (5.0, 10.0),
}
PATH_TYPES = ("straight", "curved")
STRAIGHT_RATIO = 1.2
STRAIGHT_HEADING = math.radians(45.0)
#: the committed sets: data/episodes of the checkout, installed as the package tsgm.episode_sets
EPISODES_DIR = Path(str(files("tsgm.episode_sets")))


class EpisodeFileError(ValueError):
    """A malformed, corrupt or incompatible episode file; the message names file and field."""


@dataclass(frozen=True)
class Episode:
    episode_id: str
    house_seed: int
    start_position: tuple[float, float]
    start_heading: float
    goal_position: tuple[float, float]
    goal_heading: float
    geodesic_distance: float
    euclidean_distance: float
    difficulty: str
    path_type: str

    def to_json(self) -> dict:
        d = asdict(self)
        d["start_position"] = list(self.start_position)
        d["goal_position"] = list(self.goal_position)
        return d

    @classmethod
    def from_json(cls, raw: object, source: str = "episode") -> Episode:
        """The inverse of :meth:`to_json`, checked as an episode file's entries are (errors
        name ``source`` and the field)."""
        return _parse_episode(source, 0, raw)


def difficulty_of(geodesic: float) -> str | None:
    for name, (lo, hi) in DIFFICULTIES.items():
        if lo <= geodesic < hi or (name == "hard" and geodesic == hi):
            return name
    return None


def path_type_of(
    geodesic: float, euclidean: float, start_heading: float, goal_heading: float
) -> str:
    ratio = geodesic / max(euclidean, 1e-9)
    turn = abs(wrap_angle(goal_heading - start_heading))
    return "straight" if ratio <= STRAIGHT_RATIO and turn <= STRAIGHT_HEADING else "curved"


def _r(x: float) -> float:
    return float(round(float(x), 3))


def sample_episodes(
    house: House,
    count: int,
    difficulty: str,
    rng: np.random.Generator,
    starts_per_goal: int = 3,
    id_prefix: str = "ep",
    first_index: int = 0,
    max_goals: int | None = None,
    twin_rooms: bool = False,
) -> list[Episode]:
    """Sample ``count`` episodes of ``difficulty`` in ``house`` (its reachable free space).

    A goal is drawn uniformly over free space, its geodesic field computed once, and up to
    ``starts_per_goal`` starts drawn among the cells in the difficulty's distance band.
    Coordinates are rounded to mm and re-checked against the field after rounding.

    ``twin_rooms``: the goal lies in a room that has a twin (another room of its type, the
    corridor excepted) and the start in a twin: in an ``aliasing="high"`` house the goal image
    shows a room whose shell is the start room's, and only the objects tell them apart (the
    loop sets: there and back, the way home leads out of the look-alike room).
    """
    if difficulty not in DIFFICULTIES:
        raise ValueError(f"unknown difficulty {difficulty!r}; choose one of {list(DIFFICULTIES)}")
    lo, hi = DIFFICULTIES[difficulty]
    grid = house.navgrid
    free = house.free_space
    rows, cols = grid.shape
    centres_y = grid.origin[1] + (np.arange(rows) + 0.5) * grid.resolution
    centres_x = grid.origin[0] + (np.arange(cols) + 0.5) * grid.resolution
    twins = _twin_room_cells(house, centres_x, centres_y) if twin_rooms else None
    if twins is not None and not twins:
        raise RuntimeError(f"house {house.seed}: no two rooms of one type (twin_rooms=True)")
    episodes: list[Episode] = []
    goals_tried = 0
    max_goals = max_goals if max_goals is not None else 50 * count + 100
    while len(episodes) < count:
        goals_tried += 1
        if goals_tried > max_goals:
            raise RuntimeError(
                f"house {house.seed}: could not sample {count} {difficulty} "
                f"episodes (got {len(episodes)} from {max_goals} goals)"
            )
        goal = np.round(grid.sample_navigable(rng, component=free), 3)
        if not grid.is_navigable(goal):
            continue
        start_region = free
        if twins is not None:
            room = house.room_at(*goal)
            if room is None or room.index not in twins:
                continue
            start_region = free & twins[room.index]
        field = grid.geodesic_field(goal)
        band = start_region & (field.distances >= lo + 0.05) & (field.distances < hi - 0.05)
        cells = np.flatnonzero(band)
        if cells.size == 0:
            continue
        picks = rng.choice(
            cells, size=min(starts_per_goal, cells.size, count - len(episodes)), replace=False
        )
        for cell in picks:
            r, c = divmod(int(cell), cols)
            start = np.round(
                np.array([centres_x[c], centres_y[r]])
                + rng.uniform(-0.4, 0.4, 2) * grid.resolution,
                3,
            )
            if not grid.is_navigable(start):
                continue
            geo = _r(field.distance(start))
            if not math.isfinite(geo) or difficulty_of(geo) != difficulty:
                continue
            heading = _r(rng.uniform(-math.pi, math.pi))
            # Half the goals face within 45 deg of the start heading (else uniform), so both
            # path types are well represented (NRNS samples its straight/curved sets apart).
            turn = (
                rng.uniform(-STRAIGHT_HEADING, STRAIGHT_HEADING)
                if rng.random() < 0.5
                else rng.uniform(-math.pi, math.pi)
            )
            goal_heading = _r(wrap_angle(heading + turn))
            euc = _r(np.hypot(*(goal - start)))
            episodes.append(
                Episode(
                    episode_id=f"{id_prefix}-{first_index + len(episodes):05d}",
                    house_seed=int(house.seed),
                    start_position=(float(start[0]), float(start[1])),
                    start_heading=heading,
                    goal_position=(float(goal[0]), float(goal[1])),
                    goal_heading=goal_heading,
                    geodesic_distance=geo,
                    euclidean_distance=euc,
                    difficulty=difficulty,
                    path_type=path_type_of(geo, euc, heading, goal_heading),
                )
            )
    return episodes


def next_goal(
    house: House,
    position: Sequence[float],
    heading: float,
    difficulty: str,
    rng: np.random.Generator,
    episode_id: str,
    max_tries: int = 50,
) -> Episode:
    """A new goal for an agent standing at ``(position, heading)``: the episode that starts
    there and ends at a goal of ``difficulty`` drawn uniformly from the free cells in its
    distance band (multi-goal episodes: the next goal segment). Raises RuntimeError when the
    band holds no free cell reachable from here."""
    if difficulty not in DIFFICULTIES:
        raise ValueError(f"unknown difficulty {difficulty!r}; choose one of {list(DIFFICULTIES)}")
    lo, hi = DIFFICULTIES[difficulty]
    grid = house.navgrid
    start = np.asarray(position, dtype=np.float64).reshape(2)
    from_here = grid.geodesic_field(start)
    band = house.free_space & (from_here.distances >= lo + 0.05) & (
        from_here.distances < hi - 0.05)
    cells = np.flatnonzero(band)
    rows, cols = grid.shape
    for _ in range(max_tries if cells.size else 0):
        r, c = divmod(int(rng.choice(cells)), cols)
        goal = np.round(grid.origin + (np.array([c, r]) + 0.5) * grid.resolution, 3)
        if not grid.is_navigable(goal):
            continue
        geo = _r(grid.geodesic_field(goal).distance(start))  # as the env measures it
        if not math.isfinite(geo) or difficulty_of(geo) != difficulty:
            continue
        goal_heading = _r(rng.uniform(-math.pi, math.pi))
        euc = _r(np.hypot(*(goal - start)))
        return Episode(
            episode_id=episode_id, house_seed=int(house.seed),
            start_position=(float(start[0]), float(start[1])), start_heading=float(heading),
            goal_position=(float(goal[0]), float(goal[1])), goal_heading=goal_heading,
            geodesic_distance=geo, euclidean_distance=euc, difficulty=difficulty,
            path_type=path_type_of(geo, euc, float(heading), goal_heading))
    raise RuntimeError(f"house {house.seed}: could not sample a next {difficulty} goal from "
                       f"{tuple(start)}")


def area_quotas(areas: Sequence[float], total: int) -> list[int]:
    """Split ``total`` over houses in proportion to area (largest remainder, sums exactly)."""
    a = np.asarray(areas, dtype=float)
    raw = a / a.sum() * total
    quota = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - quota), kind="stable")[: total - quota.sum()]:
        quota[i] += 1
    return quota.tolist()


def _twin_room_cells(house: House, xs: np.ndarray, ys: np.ndarray) -> dict[int, np.ndarray]:
    """For each room with a twin (another room of its type; not the corridor), the grid cells
    (rows x cols, bool) of its twins."""
    gx, gy = np.meshgrid(xs, ys)
    inside = {r.index: (gx >= r.x0) & (gx <= r.x1) & (gy >= r.y0) & (gy <= r.y1)
              for r in house.rooms}
    out: dict[int, np.ndarray] = {}
    for r in house.rooms:
        others = [o.index for o in house.rooms
                  if o.type == r.type and o.index != r.index and r.type != "corridor"]
        if others:
            out[r.index] = np.logical_or.reduce([inside[i] for i in others])
    return out


def generate_episode_set(
    houses: Sequence[House], per_difficulty: int, seed: int, name: str, split: str | None = None,
    difficulties: Sequence[str] = tuple(DIFFICULTIES), twin_rooms: bool = False,
) -> EpisodeSet:
    """``per_difficulty`` episodes of each of ``difficulties`` over ``houses``, in proportion to
    area (``twin_rooms``: from a room to its look-alike twin, :func:`sample_episodes`). The
    houses share one ``aliasing`` setting, which the set records."""
    settings = sorted({h.aliasing for h in houses})
    if len(settings) != 1:
        raise ValueError(f"episode set {name!r}: houses with different aliasing settings "
                         f"{settings}; one set holds houses of one setting")
    quotas = area_quotas([h.navgrid.navigable_area() for h in houses], per_difficulty)
    episodes: list[Episode] = []
    unknown = [d for d in difficulties if d not in DIFFICULTIES]
    if unknown or not difficulties:
        raise ValueError(f"episode set {name!r}: difficulties {list(difficulties)}; choose "
                         f"among {list(DIFFICULTIES)}")
    for difficulty in difficulties:
        d_index = list(DIFFICULTIES).index(difficulty)
        for house, q in zip(houses, quotas, strict=True):
            if q == 0:
                continue
            rng = np.random.default_rng([seed, house.seed, d_index])
            episodes += sample_episodes(
                house, q, difficulty, rng, id_prefix=name, first_index=len(episodes),
                twin_rooms=twin_rooms,
            )
    return EpisodeSet(
        name=name,
        split=split or name,
        episodes=tuple(episodes),
        agent_radius=houses[0].agent_radius,
        nav_resolution=houses[0].nav_resolution,
        aliasing=settings[0],
    )


@dataclass(frozen=True)
class EpisodeSet:
    name: str
    split: str
    episodes: tuple[Episode, ...]
    agent_radius: float = 0.18
    nav_resolution: float = 0.05
    generator_version: int = GENERATOR_VERSION
    geodesic_version: int = GEODESIC_VERSION
    #: the house generator's setting (tsgm.sim.house.ALIASING) every house_seed is built with
    aliasing: str = "none"

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, i: int) -> Episode:
        return self.episodes[i]

    def house(self, seed: int) -> House:
        """House ``seed`` as this set's episodes were made in (its radius, grid, aliasing)."""
        from tsgm.sim.house import generate_house

        return generate_house(seed, self.agent_radius, self.nav_resolution, self.aliasing)

    def to_json(self) -> dict:
        return {
            "schema_version": SCHEMA_VERSION,
            "generator_version": self.generator_version,
            "geodesic_version": self.geodesic_version,
            "name": self.name,
            "split": self.split,
            "agent_radius": self.agent_radius,
            "nav_resolution": self.nav_resolution,
            # written only when set: the files of the free-plan sets stay byte-identical
            **({"aliasing": self.aliasing} if self.aliasing != "none" else {}),
            "episodes": [e.to_json() for e in self.episodes],
        }

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(self.to_json(), indent=None, separators=(",", ":"))
        # one episode per line: diffs of committed sets stay readable
        text = text.replace('},{"episode_id"', '},\n{"episode_id"')
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(text + "\n")
        tmp.replace(path)
        return path

    def subset(self, per_difficulty: int, name: str) -> EpisodeSet:
        """The first ``per_difficulty`` episodes of each difficulty, round-robin over houses
        so a small subset still covers many houses."""
        chosen: list[Episode] = []
        for difficulty in DIFFICULTIES:
            by_house: dict[int, list[Episode]] = {}
            for e in self.episodes:
                if e.difficulty == difficulty:
                    by_house.setdefault(e.house_seed, []).append(e)
            queues = [by_house[s] for s in sorted(by_house)]
            picked: list[Episode] = []
            while len(picked) < per_difficulty and any(queues):
                for q in queues:
                    if q and len(picked) < per_difficulty:
                        picked.append(q.pop(0))
            chosen += picked
        return EpisodeSet(
            name=name,
            split=self.split,
            episodes=tuple(chosen),
            agent_radius=self.agent_radius,
            nav_resolution=self.nav_resolution,
            generator_version=self.generator_version,
            geodesic_version=self.geodesic_version,
            aliasing=self.aliasing,
        )

    def summary(self) -> dict:
        eps = self.episodes
        return {
            "name": self.name,
            "split": self.split,
            **({"aliasing": self.aliasing} if self.aliasing != "none" else {}),
            "episodes": len(eps),
            "houses": len({e.house_seed for e in eps}),
            "difficulty": dict(Counter(e.difficulty for e in eps)),
            "path_type": dict(Counter(e.path_type for e in eps)),
            "by_difficulty_and_type": {
                f"{d}/{t}": n
                for (d, t), n in sorted(Counter((e.difficulty, e.path_type) for e in eps).items())
            },
            "mean_geodesic_m": round(float(np.mean([e.geodesic_distance for e in eps])), 3)
            if eps
            else 0.0,
        }


# ------------------------------------------------------------------------------------------
# Loading with validation
# ------------------------------------------------------------------------------------------
_FIELDS: dict[str, type | tuple[type, ...]] = {
    "episode_id": str,
    "house_seed": int,
    "start_position": list,
    "start_heading": (int, float),
    "goal_position": list,
    "goal_heading": (int, float),
    "geodesic_distance": (int, float),
    "euclidean_distance": (int, float),
    "difficulty": str,
    "path_type": str,
}


def _fail(path: Path | str, where: str, msg: str) -> EpisodeFileError:
    return EpisodeFileError(f"{path}: {where}: {msg}")


def _parse_episode(path: Path | str, i: int, raw: object) -> Episode:
    where = f"episodes[{i}]"
    if not isinstance(raw, dict):
        raise _fail(path, where, f"expected an object, got {type(raw).__name__}")
    for key, typ in _FIELDS.items():
        if key not in raw:
            raise _fail(path, f"{where}.{key}", "missing field")
        v = raw[key]
        if isinstance(v, bool) or not isinstance(v, typ):
            raise _fail(path, f"{where}.{key}", f"expected {typ}, got {v!r}")
    extra = set(raw) - set(_FIELDS)
    if extra:
        raise _fail(path, where, f"unknown field(s) {sorted(extra)}")
    for key in ("start_position", "goal_position"):
        v = raw[key]
        if len(v) != 2 or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v
        ):
            raise _fail(path, f"{where}.{key}", f"expected [x, y] finite numbers, got {v!r}")
    for key in ("start_heading", "goal_heading", "geodesic_distance", "euclidean_distance"):
        if not math.isfinite(raw[key]):
            raise _fail(path, f"{where}.{key}", f"not finite: {raw[key]!r}")
    if raw["difficulty"] not in DIFFICULTIES:
        raise _fail(
            path, f"{where}.difficulty", f"{raw['difficulty']!r} is not one of {list(DIFFICULTIES)}"
        )
    if raw["path_type"] not in PATH_TYPES:
        raise _fail(path, f"{where}.path_type", f"{raw['path_type']!r} is not one of {PATH_TYPES}")
    if raw["geodesic_distance"] <= 0:
        raise _fail(
            path, f"{where}.geodesic_distance", f"must be > 0, got {raw['geodesic_distance']}"
        )
    return Episode(
        episode_id=raw["episode_id"],
        house_seed=raw["house_seed"],
        start_position=(float(raw["start_position"][0]), float(raw["start_position"][1])),
        start_heading=float(raw["start_heading"]),
        goal_position=(float(raw["goal_position"][0]), float(raw["goal_position"][1])),
        goal_heading=float(raw["goal_heading"]),
        geodesic_distance=float(raw["geodesic_distance"]),
        euclidean_distance=float(raw["euclidean_distance"]),
        difficulty=raw["difficulty"],
        path_type=raw["path_type"],
    )


def load_episode_set(path: str | Path) -> EpisodeSet:
    """Load and validate an episode file; errors name the file and the offending field."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"episode file not found: {path}")
    try:
        doc = json.loads(path.read_text())
    except UnicodeDecodeError as e:
        raise EpisodeFileError(f"{path}: not UTF-8 text ({e})") from None
    except json.JSONDecodeError as e:
        raise EpisodeFileError(
            f"{path}: corrupt or truncated JSON at line {e.lineno} column {e.colno}: {e.msg}"
        ) from None
    if not isinstance(doc, dict):
        raise EpisodeFileError(f"{path}: top level must be an object")
    version = doc.get("schema_version")
    if version != SCHEMA_VERSION:
        raise _fail(path, "schema_version", f"expected {SCHEMA_VERSION}, got {version!r}")
    gen = doc.get("generator_version")
    if gen != GENERATOR_VERSION:
        raise _fail(
            path,
            "generator_version",
            f"made with house generator {gen!r}, this code has {GENERATOR_VERSION}: "
            "regenerate the set with tsgm-episodes generate",
        )
    geo = doc.get("geodesic_version")
    if geo != GEODESIC_VERSION:
        raise _fail(
            path,
            "geodesic_version",
            f"distances computed with geodesic version {geo!r}, this code has "
            f"{GEODESIC_VERSION}: regenerate the set with tsgm-episodes generate",
        )
    for key, typ in (
        ("name", str),
        ("split", str),
        ("episodes", list),
        ("agent_radius", (int, float)),
        ("nav_resolution", (int, float)),
    ):
        if key not in doc:
            raise _fail(path, key, "missing field")
        if not isinstance(doc[key], typ) or isinstance(doc[key], bool):
            raise _fail(path, key, f"expected {typ}, got {doc[key]!r}")
    if not doc["episodes"]:
        raise _fail(path, "episodes", "empty")
    aliasing = doc.get("aliasing", "none")
    if aliasing not in ALIASING:
        raise _fail(path, "aliasing", f"{aliasing!r} is not a house generator setting; choose "
                    f"one of {', '.join(ALIASING)}")
    episodes = tuple(_parse_episode(path, i, raw) for i, raw in enumerate(doc["episodes"]))
    dup = [k for k, n in Counter(e.episode_id for e in episodes).items() if n > 1]
    if dup:
        raise _fail(path, "episodes", f"duplicate episode_id(s) {dup[:5]}")
    return EpisodeSet(
        name=doc["name"],
        split=doc["split"],
        episodes=episodes,
        agent_radius=float(doc["agent_radius"]),
        nav_resolution=float(doc["nav_resolution"]),
        generator_version=gen,
        geodesic_version=geo,
        aliasing=aliasing,
    )


def resolve_episode_file(name_or_path: str | Path) -> Path:
    """``"test"``, ``"test_mini"``, ... name a committed set under data/episodes; else a path."""
    p = Path(name_or_path)
    if p.suffix == ".json" or p.exists():
        return p
    candidate = EPISODES_DIR / f"{name_or_path}.json"
    if not candidate.exists():
        known = sorted(f.stem for f in EPISODES_DIR.glob("*.json"))
        raise FileNotFoundError(
            f"no episode set named {name_or_path!r} in {EPISODES_DIR}; known sets: {known}"
        )
    return candidate


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def check_episode_in_house(episode: Episode, house: House) -> None:
    """Raise a ValueError naming the episode if its start or goal is not navigable."""
    grid = house.navgrid
    for key in ("start_position", "goal_position"):
        xy = getattr(episode, key)
        if not grid.is_navigable(np.asarray(xy)):
            raise ValueError(
                f"episode {episode.episode_id}: {key} {xy} is not navigable in "
                f"house {house.seed} (episode file from another generator?)"
            )
