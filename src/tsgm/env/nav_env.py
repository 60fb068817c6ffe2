"""``tsgm/ImageGoalNav-v0``: image-goal navigation in procedural MuJoCo houses.

Two ways to get episodes:

- ``split="test" | "val" | "test_mini" | ...`` (or ``episodes=<path>``): play a fixed episode set
  in order. ``reset()`` moves to the next episode (wrapping around); ``reset(seed=s)`` restarts
  the sequence at its first episode (seeding the noise); ``reset(options={"episode_index": i})``
  plays episode ``i``. ``episode_indices=[...]`` restricts the env to a subset (sharding over
  vector envs).
- ``house_seed=<any int>``: build that house and sample an episode of ``difficulty`` at every
  reset from the env's RNG (``reset(seed=s)`` makes it reproducible). ``house_seed=[...]`` (a
  list, e.g. the training split for PPO) draws a house from the list every
  ``episodes_per_house`` resets (a new house costs an MJCF compile, ~0.1-0.3 s);
  ``difficulty=[...]`` draws the difficulty of each episode from the list.

Either way, ``reset(options={"episode": Episode})`` plays the given episode (the next goal of a
multi-goal collection starts where the agent stopped, :func:`tsgm.env.episodes.next_goal`).

``houses=[House, ...]``: hand-built houses (:func:`tsgm.sim.house.build_house`), played
wherever an episode or ``house_seed`` names their seed, instead of the generated house.

Observations (Dict; no pose unless ``include_pose=True`` - TSGM uses none):
``rgb`` (H, W, 3) uint8 and ``depth`` (H, W) float32 metres of the current panorama,
``goal_rgb``/``goal_depth`` rendered at the goal pose, detections for both
(``det_*`` / ``goal_det_*``, see :mod:`tsgm.env.detectors`), and ``collided`` () int8: 1 when
the move that led to this observation was blocked (habitat's collision sensor; 0 after reset).

Motion (:mod:`tsgm.sim.motion`): a blocked forward step slides along the obstacle
(``sliding=True``, habitat-sim's behaviour) or, with ``sliding=False``, does not move.
``max_stuck_steps=N`` truncates the episode after N consecutive stuck steps: blocked forward
steps that move less than ``STUCK_DISTANCE`` (1 cm; a slide along a wall that gets somewhere is
not stuck). Turns in between neither count nor reset the run; a forward step that moves resets
it. ``None`` (the default, and the fixed evaluation sets') never ends an episode so.
``info["stuck"]`` says it happened. ``path_length`` adds what a step travelled (a slide: to the
wall, then along it).

Reward (used by PPO), ``reward``: ``"progress"``, geodesic progress ``d_{t-1} - d_t`` plus a
small per-step ``slack_reward``, plus ``success_reward`` (10) on a successful stop; or
``"paper"``, the authors' image-goal reward (their ``env_utils/imagegoal_env.py``):
``0.2 * max(d_{t-1} - d_t, 0)`` plus the slack (-0.001 in their config) plus ``success_reward *
SPL`` on a successful stop. ``collision_reward`` (0, the paper's, by default; a negative value
is a penalty) is added on every step whose move was blocked (``info["collided"]``, slides
included). Success = STOP within
``success_distance`` (1 m, geodesic). SPL = S * l / max(p, l). Soft SPL (habitat) =
(1 - d_T / d_0) * l / max(p, l) (:mod:`tsgm.env.measures`; both 0 until the episode ends). The
episode ends on STOP, or is truncated after ``max_steps`` (a STOP on the last allowed step
ends it as a STOP).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from tsgm.env.detectors import Detections, DetectorNoise, make_detector
from tsgm.env.episodes import (
    DIFFICULTIES,
    EPISODES_DIR,
    Episode,
    EpisodeSet,
    check_episode_in_house,
    load_episode_set,
    path_type_of,
    resolve_episode_file,
    sample_episodes,
)
from tsgm.env.measures import EpisodeMeasures, EpisodeProgress, spl
from tsgm.sim.actions import NUM_ACTIONS, Action, parse_action
from tsgm.sim.catalog import NUM_COCO_CLASSES
from tsgm.sim.house import ALIASING, House
from tsgm.sim.mjcf import ZFAR, CameraRig
from tsgm.sim.motion import ActuationNoise, apply_action
from tsgm.sim.oracle import ShortestPathFollower
from tsgm.sim.simulator import Simulator

MAX_INSTANCE_ID = 10_000
STUCK_DISTANCE = 0.01
"""Metres: a blocked forward step that moves less than this is a stuck step."""
REWARDS = ("progress", "paper")
PAPER_PROGRESS_SCALE = 0.2  # the reference's weight on geodesic progress (reward="paper")
ENV_STATE_FORMAT = 1  # ImageGoalNavEnv.env_state's layout


class ImageGoalNavEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        split: str | None = "test",
        episodes: str | Path | EpisodeSet | None = None,
        house_seed: int | list[int] | None = None,
        houses: list[House] | None = None,
        difficulty: str | list[str] = "medium",
        episodes_per_house: int = 1,
        episode_indices: list[int] | None = None,
        rig: CameraRig | dict | None = None,
        detector: str = "gt",
        detector_noise: DetectorNoise | dict | None = None,
        max_detections: int = 32,
        min_detection_pixels: int = 12,
        include_pose: bool = False,
        max_steps: int = 500,
        success_distance: float = 1.0,
        success_reward: float = 10.0,
        slack_reward: float = -0.01,
        reward: str = "progress",
        collision_reward: float = 0.0,
        forward_step: float = 0.25,
        turn_angle_deg: float = 10.0,
        actuation_noise: ActuationNoise | dict | None = None,
        oracle_stop_radius: float = 0.5,
        agent_radius: float = 0.18,
        sliding: bool = True,
        max_stuck_steps: int | None = None,
        aliasing: str | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if isinstance(rig, dict):
            rig = CameraRig(**rig)
        if isinstance(actuation_noise, dict):
            actuation_noise = ActuationNoise(**actuation_noise)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.rig = rig or CameraRig()
        self.sim = Simulator(self.rig, agent_radius=agent_radius)
        for house in houses or ():
            self.sim.add_house(house)
        self.detector = make_detector(
            detector, max_detections, min_detection_pixels, detector_noise
        )
        self.include_pose = include_pose
        self.max_steps = int(max_steps)
        self.success_distance = float(success_distance)
        self.success_reward = float(success_reward)
        self.measures = EpisodeMeasures(self.success_distance)
        self.slack_reward = float(slack_reward)
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        self.reward = reward
        self.collision_reward = float(collision_reward)
        self.forward_step = float(forward_step)
        self.turn_angle = math.radians(turn_angle_deg)
        self.actuation_noise = actuation_noise
        self.oracle_stop_radius = float(oracle_stop_radius)
        self.sliding = bool(sliding)
        if max_stuck_steps is not None and (isinstance(max_stuck_steps, bool)
                                            or int(max_stuck_steps) < 1):
            raise ValueError(f"max_stuck_steps must be None or >= 1, got {max_stuck_steps!r}")
        self.max_stuck_steps = None if max_stuck_steps is None else int(max_stuck_steps)

        # --- where the episodes come from ---
        self.episode_set: EpisodeSet | None = None
        self.house_seed: int | None = None
        if house_seed is not None:
            seeds = list(house_seed) if isinstance(house_seed, (list, tuple)) else [house_seed]
            bad = [h for h in seeds
                   if isinstance(h, bool) or not isinstance(h, (int, np.integer))]
            if bad or not seeds:
                raise ValueError(f"house_seed must be an int or a list of ints, got "
                                 f"{house_seed!r}")
            difficulties = (list(difficulty) if isinstance(difficulty, (list, tuple))
                            else [difficulty])
            unknown = [d for d in difficulties if d not in DIFFICULTIES]
            if unknown or not difficulties:
                raise ValueError(
                    f"unknown difficulty {unknown or difficulty!r}; choose one of "
                    f"{list(DIFFICULTIES)} (or a list of them)"
                )
            if int(episodes_per_house) < 1:
                raise ValueError(f"episodes_per_house must be >= 1, got {episodes_per_house}")
            self.house_seeds = [int(h) for h in seeds]
            self.house_seed = self.house_seeds[0]
            self.difficulties = difficulties
            self.difficulty = difficulties[0]
            self.episodes_per_house = int(episodes_per_house)
            self._episodes_in_house = self.episodes_per_house  # draw at the first reset
        else:
            if isinstance(episodes, EpisodeSet):
                self.episode_set = episodes
            else:
                source = episodes if episodes is not None else split
                if source is None:
                    raise ValueError("give split=, episodes= or house_seed=")
                committed = sorted(f.stem for f in EPISODES_DIR.glob("*.json"))
                if episodes is None and split not in committed:
                    raise ValueError(
                        f"unknown split {split!r}; choose one of {committed}, or pass "
                        "episodes=<file> or house_seed=<int>"
                    )
                self.episode_set = load_episode_set(resolve_episode_file(source))
            n = len(self.episode_set)
            self._indices = list(range(n)) if episode_indices is None else list(episode_indices)
            bad = [i for i in self._indices if not 0 <= i < n]
            if bad or not self._indices:
                raise ValueError(
                    f"episode_indices {bad or '[]'} out of range for "
                    f"{self.episode_set.name} ({n} episodes)"
                )
            self._cursor = -1
        # the house generator's setting: the episode set's, or aliasing= with house_seed
        if self.episode_set is not None:
            if aliasing is not None and aliasing != self.episode_set.aliasing:
                raise ValueError(f"aliasing={aliasing!r}, but episode set "
                                 f"{self.episode_set.name!r} was made in "
                                 f"aliasing={self.episode_set.aliasing!r} houses")
            aliasing = self.episode_set.aliasing
        elif aliasing is not None and aliasing not in ALIASING:
            raise ValueError(f"aliasing={aliasing!r}: choose one of {', '.join(ALIASING)}")
        self.aliasing = aliasing or "none"
        self.sim.aliasing = self.aliasing

        # --- spaces ---
        h, w = self.rig.height, self.rig.pano_width
        k = self.detector.max_detections
        obs: dict[str, spaces.Space] = {}
        for prefix in ("", "goal_"):
            obs[f"{prefix}rgb"] = spaces.Box(0, 255, (h, w, 3), np.uint8)
            obs[f"{prefix}depth"] = spaces.Box(0.0, np.float32(ZFAR), (h, w), np.float32)
            obs[f"{prefix}det_boxes"] = spaces.Box(0.0, float(max(h, w)), (k, 4), np.float32)
            obs[f"{prefix}det_categories"] = spaces.Box(0, NUM_COCO_CLASSES - 1, (k,), np.int64)
            obs[f"{prefix}det_scores"] = spaces.Box(0.0, 1.0, (k,), np.float32)
            obs[f"{prefix}det_instance_ids"] = spaces.Box(-1, MAX_INSTANCE_ID, (k,), np.int64)
            obs[f"{prefix}det_mask"] = spaces.Box(0, 1, (k,), np.int8)
        obs["collided"] = spaces.Box(0, 1, (), np.int8)
        if include_pose:
            obs["pose"] = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Discrete(NUM_ACTIONS)

        self.episode: Episode | None = None
        self._field_cache: OrderedDict = OrderedDict()
        self._goal_obs: dict[str, np.ndarray] | None = None

    # ------------------------------------------------------------------------------------
    def _next_episode(self, seed: int | None, options: dict | None) -> Episode:
        options = options or {}
        if "episode" in options:  # a given episode (e.g. the next goal of a multi-goal run)
            ep = options["episode"]
            if not isinstance(ep, Episode):
                raise ValueError(f"options['episode'] must be an Episode, got {type(ep)}")
            return ep
        if self.episode_set is not None:
            if "episode_index" in options:
                idx = options["episode_index"]
                if not isinstance(idx, (int, np.integer)) or not 0 <= idx < len(self.episode_set):
                    raise ValueError(
                        f"options['episode_index']={idx!r} out of range for "
                        f"{self.episode_set.name} ({len(self.episode_set)} episodes)"
                    )
                return self.episode_set[int(idx)]
            self._cursor = 0 if seed is not None else (self._cursor + 1) % len(self._indices)
            return self.episode_set[self._indices[self._cursor]]
        if len(self.house_seeds) > 1:
            if seed is not None or self._episodes_in_house >= self.episodes_per_house:
                self.house_seed = self.house_seeds[int(self.np_random.integers(
                    len(self.house_seeds)))]
                self._episodes_in_house = 0
            self._episodes_in_house += 1
        difficulty = options.get("difficulty")
        if difficulty is None:
            difficulty = (self.difficulties[int(self.np_random.integers(len(self.difficulties)))]
                          if len(self.difficulties) > 1 else self.difficulty)
        house = self.sim.get_house(self.house_seed)
        (ep,) = sample_episodes(
            house,
            1,
            difficulty,
            self.np_random,
            starts_per_goal=1,
            id_prefix=f"house{self.house_seed}",
            max_goals=200,
        )
        return ep

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        ep = self._next_episode(seed, options)
        self._enter_episode(ep)
        # goal observation, rendered once at the goal pose
        gx, gy = ep.goal_position
        goal_pano = self.sim.render_at(gx, gy, ep.goal_heading)
        goal_det = self.detector(goal_pano.instance, rng=self.np_random)
        self._goal_obs = {
            "goal_rgb": goal_pano.rgb,
            "goal_depth": goal_pano.depth,
            **_det_obs(goal_det, "goal_det_"),
        }
        self.position = np.array(ep.start_position, dtype=np.float64)
        self.heading = float(ep.start_heading)
        self.steps = 0
        self.path_length = 0.0
        self.stopped = False
        self.stuck = False
        self._stuck_run = 0
        self._collided = False
        self._start_distance = float(self._field.distance(self.position))
        self._distance = self._start_distance
        self.measures.reset(self._progress())
        obs = self._observe()
        return obs, self._info()

    def step(self, action):
        if self.episode is None:
            raise RuntimeError("step() before reset()")
        if self.stopped or self.stuck or self.steps >= self.max_steps:
            raise RuntimeError("step() after the episode ended; call reset()")
        try:
            act = parse_action(action)
        except ValueError as e:
            raise ValueError(
                f"{e} (action space: Discrete({NUM_ACTIONS}), ids "
                f"{[(a.value, a.name) for a in Action]})"
            ) from None
        prev = self._distance
        result = apply_action(
            self.sim.house.navgrid,
            self.position,
            self.heading,
            act,
            forward_step=self.forward_step,
            turn_angle=self.turn_angle,
            rng=self.np_random,
            noise=self.actuation_noise,
            sliding=self.sliding,
        )
        moved = float(np.hypot(*(result.position - self.position)))
        self.path_length += result.distance  # a slide: to the wall, then along it
        self.position, self.heading = result.position, result.heading
        self._collided = result.collided
        if result.collided and moved < STUCK_DISTANCE:
            self._stuck_run += 1
        elif act == Action.MOVE_FORWARD:  # a free step, or a slide that got somewhere
            self._stuck_run = 0
        self.steps += 1
        self._distance = float(self._field.distance(self.position))
        progress = prev - self._distance
        if self.reward == "paper":
            progress = PAPER_PROGRESS_SCALE * max(progress, 0.0)
        reward = progress + self.slack_reward
        if result.collided:
            reward += self.collision_reward
        terminated = act == Action.STOP
        self.stopped = terminated
        self.stuck = (not terminated and self.max_stuck_steps is not None
                      and self._stuck_run >= self.max_stuck_steps)
        self.measures.update(self._progress())
        if self.measures["success"]:
            bonus = 1.0
            if self.reward == "paper":
                bonus = spl(True, self.episode.geodesic_distance, self.path_length)
            reward += self.success_reward * bonus
        truncated = not terminated and (self.steps >= self.max_steps or self.stuck)
        obs = self._observe()
        return obs, float(reward), bool(terminated), bool(truncated), self._info()

    # ------------------------------------------------------------------------------------
    @property
    def env_state(self) -> dict[str, Any]:
        """What the next step depends on, as plain values and numpy arrays (a PPO checkpoint
        holds one per env): the RNG, where the episode source is (a fixed set's cursor, the
        sampler's house and its count), the episode, the pose and counters, the measures, and
        the goal observation, kept rather than re-rendered because its detections drew from
        the RNG. Setting it on an env built with the same arguments continues the episode
        exactly (the current observation is the caller's to keep: its detections drew from
        the RNG too)."""
        if self.episode is None:
            raise RuntimeError("env_state before reset()")
        return {
            "format": ENV_STATE_FORMAT,
            "np_random": self.np_random.bit_generator.state,
            "source": ({"cursor": self._cursor} if self.episode_set is not None else
                       {"house_seed": self.house_seed,
                        "episodes_in_house": self._episodes_in_house}),
            "episode": self.episode.to_json(),
            "goal_obs": {k: v.copy() for k, v in self._goal_obs.items()},
            "position": self.position.copy(), "heading": self.heading, "steps": self.steps,
            "path_length": self.path_length, "stopped": self.stopped, "stuck": self.stuck,
            "stuck_run": self._stuck_run, "collided": self._collided,
            "start_distance": self._start_distance, "distance": self._distance,
            "measures": self.measures.values(),
        }

    @env_state.setter
    def env_state(self, state: dict[str, Any]) -> None:
        if not isinstance(state, dict) or state.get("format") != ENV_STATE_FORMAT:
            raise ValueError(f"env_state: not an env state of format {ENV_STATE_FORMAT} "
                             f"(got {type(state).__name__} with format "
                             f"{state.get('format') if isinstance(state, dict) else None!r})")
        ep = Episode.from_json(state["episode"], "env_state")
        source = state["source"]
        if (self.episode_set is not None) != ("cursor" in source):
            raise ValueError(f"env_state: its episodes come from "
                             f"{'a fixed set' if 'cursor' in source else 'the sampler'}, this "
                             f"env's from {'a fixed set' if self.episode_set else 'the sampler'}")
        if self.episode_set is not None:
            self._cursor = int(source["cursor"])
        else:
            self.house_seed = int(source["house_seed"])
            self._episodes_in_house = int(source["episodes_in_house"])
        self.np_random.bit_generator.state = state["np_random"]
        self._enter_episode(ep)
        self._goal_obs = {k: np.array(v) for k, v in state["goal_obs"].items()}
        self.position = np.array(state["position"], dtype=np.float64)
        self.heading = float(state["heading"])
        self.steps = int(state["steps"])
        self.path_length = float(state["path_length"])
        self.stopped, self.stuck = bool(state["stopped"]), bool(state["stuck"])
        self._stuck_run = int(state["stuck_run"])
        self._collided = bool(state["collided"])
        self._start_distance = float(state["start_distance"])
        self._distance = float(state["distance"])
        self.measures.set_values(state["measures"], self._progress())
        self._last_rgb = self.sim.render_at(self.position[0], self.position[1],
                                            self.heading).rgb  # no RNG: render() as before

    def _enter_episode(self, ep: Episode) -> None:
        """Make ``ep`` the current episode: its house loaded and checked, the detector and the
        goal's geodesic field on it, no oracle yet (a reset, or a resumed env state)."""
        house = self.sim.load_house(ep.house_seed)
        check_episode_in_house(ep, house)
        self.detector.set_house(house)
        self.episode = ep
        self._field = self._goal_field(house, ep.goal_position)
        self._oracle: ShortestPathFollower | None = None

    def _observe(self) -> dict[str, np.ndarray]:
        pano = self.sim.render_at(self.position[0], self.position[1], self.heading)
        det = self.detector(pano.instance, rng=self.np_random)
        # fresh arrays every call: callers may keep (and modify) what they were given
        goal = {k: v.copy() for k, v in self._goal_obs.items()}
        obs = {"rgb": pano.rgb, "depth": pano.depth, **_det_obs(det, "det_"), **goal,
               "collided": np.array(self._collided, dtype=np.int8)}
        if self.include_pose:
            obs["pose"] = np.array([*self.position, self.heading], dtype=np.float32)
        self._last_rgb = pano.rgb
        return obs

    def _progress(self) -> EpisodeProgress:
        return EpisodeProgress(
            shortest=self.episode.geodesic_distance, start_distance=self._start_distance,
            distance=self._distance, path_length=self.path_length, collided=self._collided,
            stopped=self.stopped,
            done=self.stopped or self.stuck or self.steps >= self.max_steps)

    def _info(self) -> dict[str, Any]:
        ep = self.episode
        return {
            "episode_id": ep.episode_id,
            "house_seed": ep.house_seed,
            "difficulty": ep.difficulty,
            "path_type": ep.path_type,
            "geodesic_distance": ep.geodesic_distance,
            # distance_to_goal, success, spl, soft_spl (0 until the episode ends), collisions
            **self.measures.values(),
            "stopped": bool(self.stopped),  # the episode ended on STOP (else: truncated)
            "stuck": bool(self.stuck),  # truncated after max_stuck_steps blocked steps
            "collided": self._collided,
            "path_length": self.path_length,
            "steps": self.steps,
            "agent_position": (float(self.position[0]), float(self.position[1])),
            "agent_heading": float(self.heading),
            "progress": float(
                np.clip(1.0 - self._distance / max(self._start_distance, 1e-9), 0.0, 1.0)
            ),
            "goal_sensor": bool(self._distance < self.success_distance),
        }

    def _goal_field(self, house, goal: tuple[float, float]):
        """Geodesic field to ``goal``; the last few are kept (episodes share goals)."""
        key = (id(house.navgrid), tuple(goal))  # the field keeps its grid alive: ids stay unique
        cache = self._field_cache
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        field = house.navgrid.geodesic_field(np.asarray(goal))
        cache[key] = field
        if len(cache) > 8:
            cache.popitem(last=False)
        return field

    @property
    def goal_field(self):
        """The geodesic field to the current episode's goal (:class:`~tsgm.sim.navgrid.
        GeodesicField`), e.g. for labelling or planning around the oracle."""
        if self.episode is None:
            raise RuntimeError("goal_field before reset()")
        return self._field

    def new_oracle(self) -> ShortestPathFollower:
        """A fresh shortest-path follower to the current goal, with the env's step and stop
        radius (the one :meth:`oracle_action` uses, or one for another expert to call)."""
        if self.episode is None:
            raise RuntimeError("new_oracle() before reset()")
        return ShortestPathFollower(
            self.sim.house.navgrid,
            self._field,
            forward_step=self.forward_step,
            turn_angle=self.turn_angle,
            stop_radius=self.oracle_stop_radius,
        )

    def oracle_action(self) -> int:
        """The shortest-path follower's next action from the current pose."""
        if self.episode is None:
            raise RuntimeError("oracle_action() before reset()")
        if self._oracle is None:
            self._oracle = self.new_oracle()
        return int(self._oracle.next_action(self.position, self.heading))

    def render(self):
        if self.render_mode == "rgb_array":
            return self._last_rgb
        return None

    def close(self) -> None:
        self.sim.close()


def _det_obs(det: Detections, prefix: str) -> dict[str, np.ndarray]:
    return {
        f"{prefix}boxes": det.boxes,
        f"{prefix}categories": det.categories,
        f"{prefix}scores": det.scores,
        f"{prefix}instance_ids": det.instance_ids,
        f"{prefix}mask": det.mask,
    }


# path_type_of / replace are re-exported for convenience of callers building custom episodes
__all__ = ["REWARDS", "ImageGoalNavEnv", "path_type_of", "replace"]
