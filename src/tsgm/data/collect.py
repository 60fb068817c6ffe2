"""``tsgm-collect``: oracle-labelled episodes in the training houses, as shards.

The paper's behaviour-cloning data (Appendix A): 200 episodes per house in the 72 training
houses, 14,400 episodes. Every episode is a pure function of ``(seed, house, episode index)``:

- difficulty: ``difficulty_mix[(index + house) % len(difficulty_mix)]`` - with the default mix
  ``[easy, medium, hard]`` each house gets thirds (67/67/66 for 200, the odd one rotating
  with the house), and 72 houses give exactly 4,800 episodes of each difficulty;
- the env is reset with ``seed = episode_seed(seed, house, index)`` (a SeedSequence of the
  triple), which samples the start/goal pose; if a house cannot produce an episode of the
  difficulty from that seed (rare, small houses), attempts 1, 2, ... derive further seeds.
  The seed actually used is stored, so ``env.reset(seed=reset_seed, options={"difficulty": d})``
  in a fresh env replays the episode exactly.

Who drives (``rollout.policy``); the shortest-path oracle labels every visited state either way:

- ``oracle``: the oracle's own actions are executed (the paper's data);
- ``dart``: noise injection (Laskey et al. 2017): each step executes, with probability
  ``rollout.noise``, a random other move (forward, left, right) instead of the oracle's, so the
  data holds states off the oracle's path and the oracle's way back from them;
- ``dagger``: a DAgger round (Ross et al. 2011): the agent of ``rollout.checkpoint`` drives
  (with its own graph memory and recurrent state), and each step executes the oracle's action
  instead with probability ``rollout.beta``; its previous action is what was executed.

Who labels (``rollout.expert``): ``oracle`` (above, the paper's), or ``explorer``
(:class:`tsgm.sim.explorer.ExplorerExpert`): an expert that does not know where the goal is
until it has been in sight (``rollout.goal_view_radius``), and searches the nearest frontier of
what it has seen (``rollout.view_radius``) before. It labels any driver's states from the
poses visited so far, so ``dart`` and ``dagger`` work with it unchanged.

``stop_examples: K`` adds K STOP-labelled steps at each goal segment's end: the first K times
the oracle says STOP, a turn in place (or a forward step that stays within the oracle's stop radius)
is executed instead, so the data holds K + 1 STOP states around the goal rather than one.

Each step stores the observation the label was given at and the label (obs_t, a*_t), the action
executed from it, the final STOP step included, with geodesic distance, progress p*, goal sensor
s*, the pose at obs_t, and whether that pose is off the oracle's own path from the episode's
start (a pose it never takes, to half a step and half a turn). The driver's randomness is seeded
from the episode's triple, so a rerun writes the same shards. Layout and guarantees:
:mod:`tsgm.data.shards` and ``docs/data.md``.

Parallelism: shards are independent tasks run by ``workers`` spawned processes (spawn: forking
after a GL context hangs, and each worker builds its own env), and/or by Hydra multirun over
``job_index`` with ``num_jobs`` (job j does every num_jobs-th shard of the plan); all jobs share
one directory and one manifest (updated under a file lock). A rerun skips shards the manifest
lists whose file verifies (``verify``: size or sha256) and recollects the rest.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import queue as queue_mod
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from tsgm.config import run_dir, stage_main
from tsgm.data.shards import (
    STEP_FIELDS,
    VERIFY_MODES,
    Manifest,
    ManifestError,
    ShardError,
    ShardInfo,
    ShardWriter,
    StorageConfig,
    check_file,
    locked_manifest,
    sha256_file,
    shard_name,
    tmp_path,
    utc_now,
    write_manifest,
)
from tsgm.sim.actions import (
    ACTION_NAMES,
    MOVE_FORWARD,
    NUM_ACTIONS,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
)
from tsgm.sim.explorer import GOAL_VIEW_RADIUS, VIEW_RADIUS, ExplorerExpert

DET_KEYS = ("det_boxes", "det_categories", "det_scores", "det_instance_ids", "det_mask")
MAX_SAMPLING_ATTEMPTS = 8
POLICIES = ("oracle", "dart", "dagger")
EXPERTS = ("oracle", "explorer")
OFF_PATH_DISTANCE = 0.125  # metres: half a forward step
OFF_PATH_HEADING = math.radians(5.0)  # half a turn


# ----------------------------------------------------------------------------------------------
# typed config (conf/collect.yaml)


@dataclass
class CollectEnvConfig:
    """Env options that change the recorded data."""

    detector: str = "gt"  # gt detections carry instance ids (object-encoder labels)
    max_steps: int = 500
    max_detections: int = 32
    min_detection_pixels: int = 12
    oracle_stop_radius: float = 0.5
    sliding: bool = True  # blocked forward steps slide along walls (tsgm.sim.motion)


@dataclass
class CollectRolloutConfig:
    """Who drives the episodes; the oracle labels every visited state either way."""

    policy: str = "oracle"  # oracle | dart | dagger
    noise: float = 0.25  # dart: chance a step executes a random other move
    checkpoint: str | None = None  # dagger: the tsgm-train / tsgm-finetune checkpoint
    beta: float = 0.0  # dagger: chance a step executes the oracle's action instead
    deterministic: bool = False  # dagger: the agent's argmax instead of a sample
    round: int = 0  # the DAgger round (recorded in the manifest)
    expert: str = "oracle"  # who labels: oracle (shortest path) | explorer (tsgm.sim.explorer)
    view_radius: float = VIEW_RADIUS  # explorer: metres a pose sees for its seen map
    goal_view_radius: float = GOAL_VIEW_RADIUS  # explorer: the goal in sight within this


@dataclass
class CollectStorageConfig:
    """HDF5 storage options (see tsgm.data.shards.StorageConfig and docs/data.md)."""

    compression: str | None = "gzip"
    compression_level: int | None = 1
    chunk_steps: int = 8
    depth_dtype: str = "float16"


@dataclass
class CollectConfig:
    """Typed schema: a misspelt key or a wrong type fails before anything runs."""

    name: str = "paper"
    out_dir: str = "data/trajectories/${name}"
    split: str = "train"
    houses: list[int] | None = None  # explicit house seeds; default: the split's houses
    num_houses: int | None = None  # the first N houses of the split (None: all 72)
    episodes_per_house: int = 200
    episodes_per_shard: int = 50
    difficulty_mix: list[str] = field(default_factory=lambda: ["easy", "medium", "hard"])
    seed: int = 0
    workers: int = 2  # processes; <= 1 collects in this process
    num_jobs: int = 1  # Hydra multirun over job_index: job j takes shards j, j+n, ...
    job_index: int = 0
    verify: str = "sha256"  # how a rerun checks completed shards: size | sha256
    progress: bool = True
    stop_examples: int = 0  # K STOP-labelled steps added at each goal segment's end
    goals_per_episode: int = 1  # goals chained in one episode, the memory kept
    rollout: CollectRolloutConfig = field(default_factory=CollectRolloutConfig)
    env: CollectEnvConfig = field(default_factory=CollectEnvConfig)
    storage: CollectStorageConfig = field(default_factory=CollectStorageConfig)


ConfigStore.instance().store(name="collect_schema", node=CollectConfig)


# ----------------------------------------------------------------------------------------------
# the plan: houses x chunks of episodes, all derived from the config


@dataclass(frozen=True)
class ShardTask:
    """One shard to collect: episodes ``episode_start .. episode_start + episodes - 1``."""

    name: str
    house_seed: int
    episode_start: int
    episodes: int


def resolve_houses(cfg: Any) -> list[int]:
    """The house seeds the config asks for (explicit ``houses`` or the split's first N)."""
    from tsgm.sim.splits import split_seeds

    if cfg.houses is not None:
        houses = [int(h) for h in cfg.houses]
    else:
        houses = split_seeds(cfg.split)
        if cfg.num_houses is not None:
            if not 1 <= cfg.num_houses <= len(houses):
                raise ValueError(
                    f"num_houses={cfg.num_houses} out of range 1..{len(houses)} for split "
                    f"{cfg.split!r}"
                )
            houses = houses[: cfg.num_houses]
    if not houses or len(set(houses)) != len(houses):
        raise ValueError(f"houses must be a non-empty list of distinct seeds, got {houses}")
    return houses


def data_config(cfg: Any) -> dict[str, Any]:
    """The part of the config that defines the data (recorded in, and checked against, the
    manifest); worker counts, job slicing, verification and the progress bar are not in it."""
    from tsgm.env.episodes import DIFFICULTIES

    mix = [str(d) for d in cfg.difficulty_mix]
    bad = [d for d in mix if d not in DIFFICULTIES]
    if not mix or bad:
        raise ValueError(f"difficulty_mix {mix}: choose among {list(DIFFICULTIES)}")
    if cfg.seed < 0:
        raise ValueError(f"seed must be >= 0, got {cfg.seed}")
    if cfg.episodes_per_house < 1 or cfg.episodes_per_shard < 1:
        raise ValueError("episodes_per_house and episodes_per_shard must be >= 1")
    storage = StorageConfig(**_plain(cfg.storage))  # validates
    if cfg.stop_examples < 0:
        raise ValueError(f"stop_examples must be >= 0, got {cfg.stop_examples}")
    if cfg.goals_per_episode < 1:
        raise ValueError(f"goals_per_episode must be >= 1, got {cfg.goals_per_episode}")
    return {
        "split": str(cfg.split),
        "houses": resolve_houses(cfg),
        "episodes_per_house": int(cfg.episodes_per_house),
        "episodes_per_shard": int(cfg.episodes_per_shard),
        "difficulty_mix": mix,
        "seed": int(cfg.seed),
        "stop_examples": int(cfg.stop_examples),
        "goals_per_episode": int(cfg.goals_per_episode),
        "rollout": rollout_config(cfg.rollout),
        "env": _plain(cfg.env),
        "storage": asdict(storage),
    }


def rollout_config(rollout: Any) -> dict[str, Any]:
    """The ``rollout`` node, checked, as recorded in the manifest: a DAgger checkpoint becomes
    an absolute path with its sha256, so a rerun against a changed file is refused."""
    r = _plain(rollout)
    policy = r["policy"]
    if policy not in POLICIES:
        raise ValueError(f"rollout.policy={policy!r}: choose one of {list(POLICIES)}")
    for key in ("noise", "beta"):
        if not 0.0 <= float(r[key]) <= 1.0:
            raise ValueError(f"rollout.{key}={r[key]!r} must be in [0, 1]")
    if r["round"] < 0:
        raise ValueError(f"rollout.round must be >= 0, got {r['round']}")
    out: dict[str, Any] = {"policy": policy, "round": int(r["round"])}
    expert = r.get("expert", "oracle")
    if expert not in EXPERTS:
        raise ValueError(f"rollout.expert={expert!r}: choose one of {list(EXPERTS)}")
    if expert == "explorer":  # recorded only when not the default: older manifests still match
        view, goal_view = float(r["view_radius"]), float(r["goal_view_radius"])
        if not 0 < goal_view <= view:
            raise ValueError(f"rollout.goal_view_radius={goal_view} must be in (0, "
                             f"rollout.view_radius={view}]")
        out["expert"] = {"name": expert, "view_radius": view, "goal_view_radius": goal_view}
    if policy == "dart":
        out["noise"] = float(r["noise"])
    if policy != "dagger":
        if r["checkpoint"] is not None:
            raise ValueError(f"rollout.checkpoint={r['checkpoint']!r} is read only by "
                             "rollout.policy=dagger")
        return out
    if r["checkpoint"] is None:
        raise ValueError("rollout.policy=dagger needs rollout.checkpoint (a tsgm-train or "
                         "tsgm-finetune checkpoint to roll out)")
    path = Path(r["checkpoint"]).expanduser().resolve()
    if not path.is_file():
        raise FileNotFoundError(f"rollout.checkpoint: no checkpoint at {path}")
    return {**out, "checkpoint": str(path), "checkpoint_sha256": sha256_file(path),
            "beta": float(r["beta"]), "deterministic": bool(r["deterministic"])}


def make_plan(data_cfg: dict[str, Any]) -> list[ShardTask]:
    """Every shard of the collection, house by house, in episode order."""
    per_house, per_shard = data_cfg["episodes_per_house"], data_cfg["episodes_per_shard"]
    return [
        ShardTask(shard_name(h, s), h, s, min(per_shard, per_house - s))
        for h in data_cfg["houses"]
        for s in range(0, per_house, per_shard)
    ]


def episode_seed(seed: int, house_seed: int, index: int, attempt: int = 0) -> int:
    """The env reset seed of episode ``index`` of ``house_seed`` (64 bits from a SeedSequence
    of the triple; ``attempt`` > 0 gives the fallbacks used when sampling fails)."""
    entropy = [seed, house_seed, index] + ([attempt] if attempt else [])
    lo, hi = np.random.SeedSequence(entropy).generate_state(2, np.uint32)
    return int(lo) | (int(hi) << 32)


def episode_difficulty(mix: list[str], house_seed: int, index: int) -> str:
    """Difficulty of episode ``index`` in a house: the mix cycled, rotated by the house."""
    return mix[(index + house_seed) % len(mix)]


def _plain(node: Any) -> dict[str, Any]:
    if isinstance(node, DictConfig):
        return OmegaConf.to_container(node, resolve=True)  # type: ignore[return-value]
    return dict(node)


# ----------------------------------------------------------------------------------------------
# collecting


def make_env(env_cfg: dict[str, Any], house_seed: int, difficulty: str = "easy"):
    """The collection env for one house (``gym.make`` with the recorded env options)."""
    import gymnasium as gym

    import tsgm.env  # noqa: F401  (registers the env)
    from tsgm.env import ENV_ID

    return gym.make(ENV_ID, house_seed=house_seed, difficulty=difficulty, **env_cfg)


class OracleDriver:
    """Executes the oracle's labels (the paper's data)."""

    def start(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def choose(self, obs: dict[str, np.ndarray], label: int) -> int:
        return label

    def record(self, executed: int) -> None:
        """The action that was finally executed (after a stop example overrode the choice)."""

    def new_goal(self) -> None:
        """A new goal segment begins; the episode (and any memory) goes on."""


class DartDriver(OracleDriver):
    """DART noise: with probability ``noise`` a random move other than the label. A STOP label
    is never perturbed (the states around the goal are what ``stop_examples`` adds)."""

    def __init__(self, noise: float) -> None:
        self.noise = float(noise)

    def choose(self, obs: dict[str, np.ndarray], label: int) -> int:
        if label == STOP or self.rng.random() >= self.noise:
            return label
        moves = [a for a in (MOVE_FORWARD, TURN_LEFT, TURN_RIGHT) if a != label]
        return int(moves[int(self.rng.integers(len(moves)))])


class AgentDriver(OracleDriver):
    """A DAgger round: the checkpoint's agent drives; with probability ``beta`` a step
    executes the oracle's label instead. The agent acts at every step (its graph memory and
    recurrent state see every observation) and its previous action is the executed one."""

    def __init__(self, checkpoint: str, beta: float, deterministic: bool) -> None:
        import torch

        from tsgm.models.checkpoint import load_agent

        torch.set_num_threads(1)  # one env per worker process: no intra-op oversubscription
        self.agent = load_agent(checkpoint)
        self.beta = float(beta)
        self.deterministic = bool(deterministic)

    def start(self, rng: np.random.Generator) -> None:
        import torch

        super().start(rng)
        self.state = None
        self.generator = torch.Generator().manual_seed(int(rng.integers(2**62)))

    def choose(self, obs: dict[str, np.ndarray], label: int) -> int:
        action, self.state, _ = self.agent.act(obs, self.state, self.deterministic,
                                               generator=self.generator)
        return label if self.rng.random() < self.beta else int(action[0])

    def record(self, executed: int) -> None:
        self.state.prev_action = self.state.prev_action.new_tensor([executed])

    def new_goal(self) -> None:
        self.state.goal = None  # act re-encodes the goal; graph and recurrent state go on


class Labeler:
    """Who labels every visited state: the env's shortest-path oracle, or with ``expert`` (a
    recorded ``rollout.expert``) the exploring expert (:class:`~tsgm.sim.explorer.
    ExplorerExpert`), which must see every pose: :meth:`label` is called at each one."""

    def __init__(self, expert: dict[str, Any] | None = None) -> None:
        self.expert = expert
        self.explorer: Any = None

    def start(self, env: Any) -> None:
        """A new episode (after ``env.reset``)."""
        if self.expert is None:
            return
        u = env.unwrapped
        self.explorer = ExplorerExpert(
            u.sim.house.navgrid, u.new_oracle(), view_radius=self.expert["view_radius"],
            goal_view_radius=self.expert["goal_view_radius"], forward_step=u.forward_step,
            turn_angle=u.turn_angle)

    def new_goal(self, env: Any) -> None:
        """A new goal segment of the same episode: the explorer keeps what it has seen."""
        if self.explorer is not None:
            self.explorer.new_goal(env.unwrapped.new_oracle())

    def label(self, env: Any) -> int:
        u = env.unwrapped
        if self.explorer is None:
            return u.oracle_action()
        return self.explorer.next_action(u.position, u.heading)


def make_driver(rollout: dict[str, Any]) -> OracleDriver:
    """The driver of a recorded ``rollout`` config (:func:`rollout_config`)."""
    if rollout["policy"] == "dart":
        return DartDriver(rollout["noise"])
    if rollout["policy"] == "dagger":
        return AgentDriver(rollout["checkpoint"], rollout["beta"], rollout["deterministic"])
    return OracleDriver()


def check_checkpoint(rollout: dict[str, Any], env_cfg: dict[str, Any]) -> None:
    """Fail before any shard is written if a DAgger checkpoint cannot drive this env: it must
    load (:func:`tsgm.models.checkpoint.load_agent` names the file and what is wrong) and act on one
    observation of the collection env."""
    if rollout["policy"] != "dagger":
        return
    from tsgm.models.checkpoint import CheckpointError
    from tsgm.sim.splits import split_seeds

    try:
        driver = make_driver(rollout)
    except CheckpointError as e:
        raise CheckpointError(f"rollout.checkpoint: {e}") from None
    env = make_env(env_cfg, split_seeds("train")[0])
    try:
        obs, _ = env.reset(seed=0)
        driver.start(np.random.default_rng(0))
        try:
            driver.record(driver.choose(obs, int(env.unwrapped.oracle_action())))
        except Exception as e:
            raise ValueError(
                f"rollout.checkpoint {rollout['checkpoint']}: its agent cannot act on this "
                f"collection's observations ({type(e).__name__}: {e})"
            ) from e
    finally:
        env.close()


def stop_example_move(env: Any, rng: np.random.Generator) -> int:
    """A move for a stop example: a turn in place, or a forward step if it is free and ends
    within the oracle's stop radius (the state after it is still a STOP state)."""
    from tsgm.sim.motion import forward_target

    u = env.unwrapped
    moves = [TURN_LEFT, TURN_RIGHT]
    target = forward_target(u.position, u.heading, u.forward_step)
    grid = u.sim.house.navgrid
    if (grid.segment_is_free(u.position, target)
            and float(u.goal_field.distance(target)) <= u.oracle_stop_radius):
        moves.append(MOVE_FORWARD)
    return int(moves[int(rng.integers(len(moves)))])


def oracle_path(env: Any) -> tuple[np.ndarray, np.ndarray]:
    """Poses (positions (n, 2), headings (n,)) of the oracle's own rollout from the episode's
    start, under the env's motion."""
    from tsgm.sim.oracle import rollout_oracle

    u = env.unwrapped
    ep = u.episode
    ref = rollout_oracle(u.sim.house.navgrid, u.goal_field, ep.start_position, ep.start_heading,
                         max_steps=u.max_steps, forward_step=u.forward_step,
                         turn_angle=u.turn_angle, stop_radius=u.oracle_stop_radius,
                         success_distance=u.success_distance, sliding=u.sliding)
    return ref.positions, ref.headings


def off_path(position: Any, heading: float, path: tuple[np.ndarray, np.ndarray]) -> bool:
    """No pose of ``path`` is within half a step and half a turn of this one."""
    positions, headings = path
    near = np.hypot(*(positions - np.asarray(position)).T) <= OFF_PATH_DISTANCE
    turn = np.abs((headings - heading + math.pi) % (2 * math.pi) - math.pi) <= OFF_PATH_HEADING
    return not bool((near & turn).any())


def driver_rng(seed: int, house_seed: int, index: int) -> np.random.Generator:
    """The driver's generator for one episode (its own stream, apart from the env's)."""
    return np.random.default_rng(np.random.SeedSequence([seed, house_seed, index, 1]))


def _reset(env: Any, seed: int, house_seed: int, index: int, difficulty: str
           ) -> tuple[dict[str, np.ndarray], dict[str, Any], int]:
    """Reset to episode ``index``'s sampled start and goal; returns (obs, info, reset seed)."""
    last: Exception | None = None
    for attempt in range(MAX_SAMPLING_ATTEMPTS):
        reset_seed = episode_seed(seed, house_seed, index, attempt)
        try:
            obs, info = env.reset(seed=reset_seed, options={"difficulty": difficulty})
            return obs, info, reset_seed
        except RuntimeError as e:  # sample_episodes gave up for this seed: derive another
            if "could not sample" not in str(e):
                raise
            last = e
    raise RuntimeError(
        f"house {house_seed}: no {difficulty} episode from {MAX_SAMPLING_ATTEMPTS} seeds "
        f"for episode {index} ({last})"
    )


def _run_segment(env: Any, obs: dict[str, np.ndarray], info: dict[str, Any],
                 driver: OracleDriver, rng: np.random.Generator, stop_examples: int,
                 labeler: Labeler,
                 ) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, Any], bool, int]:
    """Drive one goal segment to its end; returns (steps, last obs, last info, whether it
    ended on a successful STOP, stop examples taken)."""
    path = oracle_path(env)
    rows: dict[str, list[Any]] = {k: [] for k in STEP_FIELDS if k not in ("episode", "t")}
    extra_stops = 0
    done = terminated = False
    while not done:
        label = labeler.label(env)
        executed = driver.choose(obs, label)
        if label == STOP and extra_stops < stop_examples:
            executed = stop_example_move(env, rng)
            extra_stops += 1
        driver.record(executed)
        rows["rgb"].append(obs["rgb"])
        rows["depth"].append(obs["depth"])
        for k in DET_KEYS:
            rows[k].append(obs[k])
        rows["action"].append(label)
        rows["executed"].append(executed)
        rows["off_path"].append(off_path(info["agent_position"], info["agent_heading"], path))
        rows["distance_to_goal"].append(info["distance_to_goal"])
        rows["progress"].append(info["progress"])
        rows["goal_sensor"].append(info["goal_sensor"])
        rows["collided"].append(info["collided"])
        rows["position"].append(info["agent_position"])
        rows["heading"].append(info["agent_heading"])
        obs, _, terminated, truncated, info = env.step(executed)
        done = terminated or truncated
    steps = {k: np.stack([np.asarray(v) for v in vals]) for k, vals in rows.items()}
    return steps, obs, info, bool(terminated and info["success"]), extra_stops


def collect_episode(
    env, seed: int, house_seed: int, index: int, difficulty: str,
    driver: OracleDriver | None = None, stop_examples: int = 0, goals: int = 1,
    expert: dict[str, Any] | None = None,
) -> list[tuple[dict[str, np.ndarray], dict[str, Any]]]:
    """Run episode ``index`` of the env's house with ``driver`` (default: the oracle), the
    oracle labelling every step; returns its goal segments as (steps, meta) pairs.

    ``steps`` holds (obs_t, a*_t, executed_t) for every step up to and including a segment's
    final STOP (or the last step before truncation). With ``goals`` > 1, a segment that ends
    on a successful STOP is followed by a new goal of the same difficulty from where the agent
    stands (:func:`tsgm.env.episodes.next_goal`), the driver's memory kept, up to ``goals``
    segments; each segment's meta has its own goal, ``goal_index`` and ``chained`` (it
    continues the previous segment's episode). ``expert``: a recorded ``rollout.expert``
    labels instead of the oracle (:class:`Labeler`)."""
    from tsgm.env.episodes import next_goal

    u = env.unwrapped
    driver = driver or OracleDriver()
    obs, info, reset_seed = _reset(env, seed, house_seed, index, difficulty)
    rng = driver_rng(seed, house_seed, index)
    driver.start(rng)
    labeler = Labeler(expert)
    labeler.start(env)
    segments = []
    for k in range(goals):
        if k:  # the next goal, from here; the episode (and the driver's memory) goes on
            try:
                ep = next_goal(u.sim.house, u.position, u.heading, difficulty, rng,
                               f"h{house_seed}-e{index:04d}-g{k}")
            except RuntimeError:  # no goal of the band reachable from here: the episode ends
                break
            obs, info = env.reset(options={"episode": ep})
            driver.new_goal()
            labeler.new_goal(env)
        steps, obs, info, reached, extra_stops = _run_segment(env, obs, info, driver, rng,
                                                              stop_examples, labeler)
        ep = u.episode
        meta = {
            # stored ids are ours: the env numbers every sampled episode 0
            "episode_id": f"h{house_seed}-e{index:04d}" + (f"-g{k}" if k else ""),
            "episode_index": index,
            "goal_index": k,
            "chained": k > 0,
            "reset_seed": reset_seed,
            "house_seed": ep.house_seed,
            "start_position": ep.start_position,
            "start_heading": ep.start_heading,
            "goal_position": ep.goal_position,
            "goal_heading": ep.goal_heading,
            "geodesic_distance": ep.geodesic_distance,
            "euclidean_distance": ep.euclidean_distance,
            "difficulty": ep.difficulty,
            "path_type": ep.path_type,
            "success": info["success"],
            "truncated": not u.stopped,
            "spl": info["spl"],
            "path_length": info["path_length"],
            "collisions": info["collisions"],
            "off_path_steps": int(steps["off_path"].sum()),
            "stop_examples": extra_stops,
            **{key: obs[key] for key in ("goal_rgb", "goal_depth")
               + tuple(f"goal_{d}" for d in DET_KEYS)},
        }
        segments.append((steps, meta))
        if not reached:
            break
    return segments


def episode_stats(segments: list[tuple[dict[str, np.ndarray], dict[str, Any]]]
                  ) -> dict[str, Any]:
    """What the collection's metrics sum over episodes (labels, executed actions, off-path
    steps, collisions, goal segments, successes: an episode succeeds when its last segment
    does)."""
    steps = [s for s, _ in segments]
    metas = [m for _, m in segments]
    labels = np.concatenate([s["action"] for s in steps])
    executed = np.concatenate([s["executed"] for s in steps])
    return {
        "steps": len(labels),
        "success": bool(metas[-1]["success"]),
        "difficulty": metas[0]["difficulty"],
        "segments": len(segments),
        "labels": np.bincount(labels, minlength=NUM_ACTIONS).tolist(),
        "executed": np.bincount(executed, minlength=NUM_ACTIONS).tolist(),
        "off_path": sum(int(m["off_path_steps"]) for m in metas),
        "collisions": sum(int(m["collisions"]) for m in metas),
        "stop_examples": sum(int(m["stop_examples"]) for m in metas),
    }


def collect_shard(
    task: ShardTask,
    data_cfg: dict[str, Any],
    out_dir: str | Path,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    driver: OracleDriver | None = None,
) -> ShardInfo:
    """Collect one shard's episodes and write it (``<name>.tmp``, then atomic rename).
    ``driver``: made from the config when not given (a worker reuses its agent)."""
    out_dir = Path(out_dir)
    mix = data_cfg["difficulty_mix"]
    driver = driver or make_driver(data_cfg["rollout"])
    env = make_env(data_cfg["env"], task.house_seed, mix[0])
    try:
        u = env.unwrapped
        dims = {"H": u.rig.height, "W": u.rig.pano_width, "K": u.detector.max_detections}
        attrs = {**collection_versions(), "config": data_cfg}
        with ShardWriter(
            out_dir / task.name,
            house_seed=task.house_seed,
            episode_start=task.episode_start,
            dims=dims,
            storage=StorageConfig(**data_cfg["storage"]),
            attrs=attrs,
        ) as writer:
            for index in range(task.episode_start, task.episode_start + task.episodes):
                difficulty = episode_difficulty(mix, task.house_seed, index)
                try:
                    segments = collect_episode(
                        env, data_cfg["seed"], task.house_seed, index, difficulty, driver,
                        data_cfg["stop_examples"], data_cfg["goals_per_episode"],
                        data_cfg["rollout"].get("expert"),
                    )
                except Exception as e:
                    raise RuntimeError(f"{task.name}: episode {index} ({difficulty}): {e}") from e
                for steps, meta in segments:
                    writer.add_episode(steps, meta)
                if on_episode is not None:
                    on_episode(episode_stats(segments))
            return writer.finish()
    finally:
        env.close()


def collection_versions() -> dict[str, int]:
    """The code versions a collection records (shard attributes and manifest): data made by
    different ones is not comparable, and cannot be resumed or mixed."""
    from tsgm import sim
    from tsgm.data.shards import FORMAT_VERSION
    from tsgm.sim.motion import MOTION_VERSION
    from tsgm.sim.navgrid import GEODESIC_VERSION

    return {"generator_version": sim.GENERATOR_VERSION, "geodesic_version": GEODESIC_VERSION,
            "motion_version": MOTION_VERSION, "format_version": FORMAT_VERSION}


# --- worker processes (spawned) ---
_PROGRESS: Any = None
_DRIVERS: dict[str, OracleDriver] = {}  # one per rollout config in each worker (agent loaded once)


def _init_worker(progress_queue: Any) -> None:
    global _PROGRESS
    _PROGRESS = progress_queue


def _worker_collect(
    task: ShardTask, data_cfg: dict[str, Any], out_dir: str
) -> tuple[ShardInfo, float]:
    t0 = time.perf_counter()
    key = json.dumps(data_cfg["rollout"], sort_keys=True)
    if key not in _DRIVERS:
        _DRIVERS[key] = make_driver(data_cfg["rollout"])
    info = collect_shard(task, data_cfg, out_dir, _PROGRESS.put, _DRIVERS[key])
    return info, time.perf_counter() - t0


# ----------------------------------------------------------------------------------------------
# the stage


def _check_compatible(manifest: Manifest, data_cfg: dict, versions: dict, out: Path) -> None:
    diffs = [
        k
        for k in sorted(set(data_cfg) | set(manifest.config))
        if data_cfg.get(k) != manifest.config.get(k)
    ]
    diffs += [f"versions.{k}" for k in versions if manifest.versions.get(k) != versions[k]]
    if diffs:
        raise ManifestError(
            f"{out} holds a collection made with a different config or code version "
            f"(differs in: {', '.join(diffs)}); choose another name/out_dir or delete it"
        )


def run_collection(cfg: Any, metrics_dir: str | Path | None = None) -> dict[str, Any]:
    """Collect (or finish collecting) the shards of ``cfg`` that belong to this job.

    Returns the metrics (also written as ``metrics.json`` into ``metrics_dir`` if given)."""
    from tqdm import tqdm

    from tsgm.utils import write_metrics

    if cfg.verify not in VERIFY_MODES[1:]:
        raise ValueError(f"verify must be 'size' or 'sha256', got {cfg.verify!r}")
    if not 0 <= cfg.job_index < cfg.num_jobs:
        raise ValueError(f"job_index {cfg.job_index} out of range for num_jobs={cfg.num_jobs}")
    data_cfg = data_config(cfg)
    plan = make_plan(data_cfg)
    mine = plan[cfg.job_index :: cfg.num_jobs]
    out = Path(cfg.out_dir).expanduser().resolve()
    versions = collection_versions()
    # a DAgger checkpoint that cannot drive fails here, before the directory is touched
    check_checkpoint(data_cfg["rollout"], data_cfg["env"])

    with locked_manifest(out) as manifest:
        if manifest is None:
            manifest = Manifest(
                name=str(cfg.name),
                config=data_cfg,
                plan=[t.name for t in plan],
                versions=versions,
                created=utc_now(),
            )
            write_manifest(out, manifest)
        _check_compatible(manifest, data_cfg, versions, out)
    done = dict(manifest.shards)

    # leftovers of a killed run (ours only: other multirun jobs may be writing theirs)
    stale = [t.name for t in mine if tmp_path(out / t.name).exists()]
    for name in stale:
        tmp_path(out / name).unlink(missing_ok=True)
    todo: list[ShardTask] = []
    skipped, redo = [], {}
    for task in mine:
        info = done.get(task.name)
        if info is None:
            todo.append(task)
            continue
        try:
            check_file(out / task.name, info, cfg.verify)
            skipped.append(info)
        except ShardError as e:
            redo[task.name] = e.reason
            todo.append(task)
    if redo:
        with locked_manifest(out) as m:
            for name in redo:
                m.shards.pop(name, None)
            write_manifest(out, m)
        for name, reason in redo.items():
            print(f"recollecting {name}: {reason}")
    print(
        f"collect {cfg.name}: {len(mine)} shards for this job ({len(plan)} planned), "
        f"{len(skipped)} complete, {len(todo)} to collect -> {out}"
    )

    written: list[ShardInfo] = []
    difficulties: Counter[str] = Counter()
    n_eps = sum(t.episodes for t in todo)
    bar = tqdm(total=n_eps, unit="ep", disable=not cfg.progress or not todo, dynamic_ncols=True)
    counters = {"steps": 0, "episodes": 0, "successes": 0, "off_path": 0, "collisions": 0,
                "stop_examples": 0, "segments": 0}
    labels, executed = np.zeros(NUM_ACTIONS, np.int64), np.zeros(NUM_ACTIONS, np.int64)
    t0 = time.perf_counter()

    def on_episode(stats: dict[str, Any]) -> None:
        counters["steps"] += stats["steps"]
        counters["episodes"] += 1
        counters["successes"] += int(stats["success"])
        for k in ("off_path", "collisions", "stop_examples", "segments"):
            counters[k] += stats[k]
        labels[:] += stats["labels"]
        executed[:] += stats["executed"]
        difficulties[stats["difficulty"]] += 1
        bar.update(1)
        bar.set_postfix(steps_s=f"{counters['steps'] / (time.perf_counter() - t0):.0f}")

    busy = [0.0]  # seconds workers spent collecting (no process start-up)

    def on_shard(info: ShardInfo, seconds: float) -> None:
        written.append(info)
        busy[0] += seconds
        with locked_manifest(out) as m:
            assert m is not None
            m.shards[info.name] = info
            write_manifest(out, m)

    workers = max(1, min(int(cfg.workers), len(todo)))
    try:
        if workers == 1:
            for task in todo:
                t_shard = time.perf_counter()
                info = collect_shard(task, data_cfg, out, on_episode)
                on_shard(info, time.perf_counter() - t_shard)
        else:
            _run_pool(todo, data_cfg, out, workers, on_episode, on_shard)
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0

    with locked_manifest(out) as m:
        totals = m.to_json()["totals"] if m is not None else {}
        complete = bool(m and m.complete)
    steps = sum(s.steps for s in written)
    nbytes = sum(s.bytes for s in written)
    metrics = {
        "name": str(cfg.name),
        "out_dir": str(out),
        "job_index": int(cfg.job_index),
        "num_jobs": int(cfg.num_jobs),
        "workers": workers if todo else 0,
        "shards_planned": len(plan),
        "shards_this_job": len(mine),
        "shards_written": len(written),
        "shards_skipped": len(skipped),
        "shards_recollected": sorted(redo),
        "temporary_files_removed": len(stale),
        "episodes": counters["episodes"],
        "goal_segments": sum(s.episodes for s in written),  # /episodes rows
        "steps": steps,
        "successes": counters["successes"],
        # success of the executed episodes (the oracle's own with rollout.policy=oracle; with
        # several goals, an episode succeeds when it reached every one)
        "oracle_success": counters["successes"] / max(1, counters["episodes"]),
        "rollout": data_cfg["rollout"],
        "stop_examples_per_episode": data_cfg["stop_examples"],
        # the data-source table of docs/data.md, over this run's episodes
        "label_distribution": _shares(labels),
        "executed_distribution": _shares(executed),
        "off_path_share": counters["off_path"] / max(1, counters["steps"]),
        "collisions_per_episode": counters["collisions"] / max(1, counters["episodes"]),
        "goal_segments_per_episode": counters["segments"] / max(1, counters["episodes"]),
        "stop_labels_per_episode": int(labels[STOP]) / max(1, counters["episodes"]),
        "episodes_by_difficulty": dict(difficulties),
        "mean_episode_steps": steps / max(1, counters["episodes"]),
        "bytes_written": nbytes,
        "mb_per_1000_steps": nbytes / max(1, steps) * 1000 / 1e6,
        "elapsed_s": elapsed,
        "steps_per_second": steps / elapsed if steps else 0.0,
        "episodes_per_minute": 60 * counters["episodes"] / elapsed if steps else 0.0,
        # per worker, without process start-up: the rate one more worker would add
        "steps_per_second_per_worker": steps / busy[0] if steps else 0.0,
        "collection_complete": complete,
        "manifest_totals": totals,
        "config": _plain(cfg) if isinstance(cfg, DictConfig) else dict(cfg),
    }
    if written:
        print(
            f"collected {metrics['episodes']} episodes / {steps} steps in {elapsed:.1f} s with "
            f"{workers} worker(s): {metrics['steps_per_second']:.1f} steps/s, "
            f"{metrics['episodes_per_minute']:.1f} episodes/min "
            f"({metrics['steps_per_second_per_worker']:.1f} steps/s per busy worker), "
            f"{metrics['mb_per_1000_steps']:.2f} MB per 1000 steps, "
            f"oracle success {metrics['oracle_success']:.3f}"
        )
    print(
        f"{out}: {totals.get('shards', 0)}/{totals.get('planned_shards', 0)} shards, "
        f"{totals.get('episodes', 0)} goal segments (= episodes with goals_per_episode=1), "
        f"{totals.get('steps', 0)} steps"
        + ("" if complete else " (incomplete: rerun to finish)")
    )
    if metrics_dir is not None:
        write_metrics(metrics_dir, metrics)
    return metrics


def _shares(counts: np.ndarray) -> dict[str, float]:
    total = max(1, int(counts.sum()))
    return {name: int(c) / total for name, c in zip(ACTION_NAMES, counts, strict=True)}


def _run_pool(
    todo: list[ShardTask],
    data_cfg: dict[str, Any],
    out: Path,
    workers: int,
    on_episode: Callable[[dict[str, Any]], None],
    on_shard: Callable[[ShardInfo, float], None],
) -> None:
    """Run shard tasks on ``workers`` spawned processes, relaying per-episode progress."""
    ctx = mp.get_context("spawn")  # forking after a GL context hangs (docs/rendering.md)
    progress = ctx.Queue()

    def drain(timeout: float) -> None:
        try:
            while True:
                on_episode(progress.get(timeout=timeout))
        except queue_mod.Empty:
            pass

    with ctx.Pool(workers, initializer=_init_worker, initargs=(progress,)) as pool:
        pending = [pool.apply_async(_worker_collect, (t, data_cfg, str(out))) for t in todo]
        while pending:
            drain(0.2)
            for r in [r for r in pending if r.ready()]:
                pending.remove(r)
                on_shard(*r.get())  # re-raises a worker's exception here
        drain(0.5)  # the last episodes' progress messages


@stage_main("collect")
def main(cfg: DictConfig) -> dict[str, Any]:
    """tsgm-collect: oracle trajectories in the training houses, as shards + manifest."""
    return run_collection(cfg, run_dir())
