"""``tsgm-evaluate``: run an agent on a fixed episode set and tabulate the paper's metrics.

Agents: ``oracle`` (the shortest-path follower: the upper bound), ``random`` (uniform over the
four actions, seeded per episode: the lower bound) and ``checkpoint`` (a ``tsgm-train``
checkpoint, through the same ``TSGMAgent.act`` that PPO rollouts use).

Per episode: success (STOP within 1 m), SPL, soft SPL, final distance to goal, episode length,
collisions. Tables: the paper's Table 1 (easy / medium / hard / overall) and Table 2 (straight /
curved x difficulty), and per house. Results stream into ``episodes.jsonl`` in the run
directory, one line per finished episode: rerunning with the same ``hydra.run.dir`` skips the
episodes already there (an interrupted evaluation resumes).

``num_envs=1`` plays the episodes one after another in one env; ``num_envs=N`` spreads them over
N envs (``vector=async``: processes; ``sync``: in this process; :mod:`tsgm.eval.vector`), each
env taking the next unplayed episode when it finishes one, the checkpoint agent batched over
the envs. Every episode is reset with the seed ``seed + index`` whichever env plays it, so a
deterministic agent (oracle; checkpoint with ``deterministic=true``; random, whose generator is
seeded per episode) gives the same row per episode for any ``num_envs`` (tested).

``figures=N`` draws the first N evaluated episodes (:mod:`tsgm.eval.figures`);
``localization=true`` runs the appendix's localisation experiment instead
(:mod:`tsgm.eval.localization`). ``python -m tsgm.eval.aggregate <multirun dir>`` tabulates
mean ± std over seeds (:mod:`tsgm.eval.aggregate`). docs/evaluation.md.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from tsgm.config import plain_config, run_dir, stage_main
from tsgm.env.measures import MEASURE_NAMES
from tsgm.eval.localization import (
    REVISIT_MIN_AGE,
    REVISIT_RADIUS,
    LocalizationGraphConfig,
    summarize_agent_localization,
)
from tsgm.utils import resolve_device

#: an episode's figures: the env's measures (tsgm.env.measures) and its length
METRICS = (*MEASURE_NAMES, "steps")
ROW_KEYS = ("episode_id", "house_seed", "difficulty", "path_type", "geodesic_distance", *METRICS,
            "stopped")
DIFFICULTIES = ("easy", "medium", "hard")
PATH_TYPES = ("straight", "curved")
AGENTS = ("oracle", "random", "blind", "checkpoint")


@dataclass
class EvaluateConfig:
    """Typed schema of conf/evaluate.yaml."""

    agent: str = "oracle"  # oracle | random | blind | checkpoint
    ckpt_path: str | None = None
    episodes: str = "test_mini"
    max_episodes: int | None = None
    max_steps: int = 500
    sliding: bool = True  # blocked forward steps slide along walls (false: they stay put)
    max_stuck_steps: int | None = None  # end an episode after N blocked steps in a row
    deterministic: bool = True
    stop_threshold: float | None = None  # checkpoint agent: STOP iff p(STOP) >= this
    goal_sensor_threshold: float | None = None  # checkpoint agent: STOP iff goal sensor >= this
    goal_similarity_threshold: float | None = None  # ... or iff cos(frozen obs, goal) >= this
    goal_similarity_gate: float | None = None  # ... and never where that cosine is below this
    tuned_stop: bool = True  # stop_threshold null: the rule tuned at training, if the ckpt has one
    graph_rules: dict[str, Any] = field(default_factory=dict)  # checkpoint: rules over its own
    blind_data: str | None = "data/trajectories/small"  # agent=blind: the n-gram's training data
    detector: str = "gt"
    device: str = "cpu"  # the agent's: cpu | auto (CUDA when visible) | cuda | cuda:<n>
    seed: int = 0
    num_envs: int = 1
    vector: str = "async"  # async | sync
    num_threads: int | None = 1  # the agent's torch intra-op threads (null: torch's default)
    figures: int = 0
    video: bool = False
    video_every: int = 0
    localization: bool = False
    graph: LocalizationGraphConfig = field(default_factory=LocalizationGraphConfig)
    progress: bool = True


ConfigStore.instance().store(name="evaluate_schema", node=EvaluateConfig)

#: the stop rules beside ``stop_threshold`` (``TSGMAgent.act``'s keywords; null: off), each
#: with the range it must lie in and what null means
STOP_RULES = {
    "goal_sensor_threshold": ((0.0, 1.0), "no goal-sensor stop"),
    "goal_similarity_threshold": ((0.0, 1.0), "no goal-similarity stop"),
    "goal_similarity_gate": ((-1.0, 1.0), "no veto on STOP"),
}

#: every stop rule's range: (lo, hi] for the thresholds (lo = 0), [lo, hi] for the gate (a cosine)
RULE_RANGES = {"stop_threshold": (0.0, 1.0), **{k: r for k, (r, _) in STOP_RULES.items()}}


def rule_out_of_range(name: str, value: float) -> str | None:
    """The interval ``value`` of the stop rule ``name`` should lie in, where it does not
    (``"(0, 1]"``); None where it does."""
    lo, hi = RULE_RANGES[name]
    if lo < value <= hi if lo == 0.0 else lo <= value <= hi:
        return None
    return f"({lo:g}, {hi:g}]" if lo == 0.0 else f"[{lo:g}, {hi:g}]"


def check_rules_fit(agent: Any, rules: dict[str, float | None], source: Any) -> None:
    """Refuse, by name, a goal-similarity rule for an agent without the cue (``source``: where
    the agent came from, for the message)."""
    for name in ("goal_similarity_threshold", "goal_similarity_gate"):
        if rules.get(name) is not None and getattr(agent, "goal_similarity", None) is None:
            raise ValueError(f"{name}={rules[name]}: the agent of {source} has no goal "
                             "similarity (trained without model.goal_similarity=true)")


#: per lane, the oracle's next action (only the oracle agent asks: a round trip to the envs)
OracleFn = Callable[[], Sequence[int]]


class OracleAgent:
    """The shortest-path follower of each env."""

    def start(self, lanes: Sequence[int], indices: Sequence[int]) -> None:
        pass

    def act(self, obs: dict, oracle: OracleFn, positions: np.ndarray) -> np.ndarray:
        return np.asarray(oracle(), dtype=np.int64)

    def lane_graph(self, lane: int) -> None:
        return None

    def episode_stats(self, lane: int) -> dict[str, Any]:
        return {}


class RandomAgent:
    """Uniform actions from a generator seeded by ``(seed, episode index)``: an episode's
    actions do not depend on which env plays it or on what was played before (resume)."""

    def __init__(self, seed: int, num_lanes: int) -> None:
        self.seed = seed
        self.rngs = [np.random.default_rng([seed, 0]) for _ in range(num_lanes)]

    def start(self, lanes: Sequence[int], indices: Sequence[int]) -> None:
        for lane, index in zip(lanes, indices, strict=True):
            self.rngs[lane] = np.random.default_rng([self.seed, index])

    def act(self, obs: dict, oracle: OracleFn, positions: np.ndarray) -> np.ndarray:
        return np.array([int(rng.integers(4)) for rng in self.rngs], dtype=np.int64)

    def lane_graph(self, lane: int) -> None:
        return None

    def episode_stats(self, lane: int) -> dict[str, Any]:
        return {}


class BlindAgent:
    """The blind baseline (:class:`tsgm.train.blind.NgramPolicy`, fit on the training episodes
    of ``blind_data``): actions sampled from the oracle's next-action distribution given the
    last 3 executed actions; it never looks. Seeded per episode like :class:`RandomAgent`."""

    def __init__(self, data_dir: str, seed: int, num_lanes: int, n: int = 3) -> None:
        from tsgm.data.dataset import TrajectoryDataset
        from tsgm.train.blind import NgramPolicy, episode_actions

        if not data_dir or not (Path(data_dir) / "manifest.json").is_file():
            raise FileNotFoundError(f"agent=blind: blind_data={data_dir} is not a tsgm-collect "
                                    f"output (no manifest.json); e.g. tsgm-collect preset=cpu "
                                    f"writes data/trajectories/small")
        ds = TrajectoryDataset(data_dir, keys=["action", "executed"], goal_keys=[],
                               verify="size")
        self.policy = NgramPolicy(episode_actions(ds), n)
        self.seed = seed
        self.rngs = [np.random.default_rng([seed, 0]) for _ in range(num_lanes)]
        self.history: list[list[int]] = [[] for _ in range(num_lanes)]

    def start(self, lanes: Sequence[int], indices: Sequence[int]) -> None:
        for lane, index in zip(lanes, indices, strict=True):
            self.rngs[lane] = np.random.default_rng([self.seed, index])
            self.history[lane] = []

    def act(self, obs: dict, oracle: OracleFn, positions: np.ndarray) -> np.ndarray:
        out = []
        for lane, rng in enumerate(self.rngs):
            p = self.policy.probabilities(self.history[lane])
            a = int(rng.choice(len(p), p=p))
            self.history[lane].append(a)
            out.append(a)
        return np.array(out, dtype=np.int64)

    def lane_graph(self, lane: int) -> None:
        return None

    def episode_stats(self, lane: int) -> dict[str, Any]:
        return {}


class CheckpointAgent:
    """A trained agent over B lanes: one batched ``TSGMAgent.act`` per step, per-lane
    ``reset_state`` when a lane starts an episode. With a graph memory it also scores the
    paper's localisation measure (:class:`~tsgm.eval.localization.AgentLocalization`)."""

    def __init__(self, path: str | Any, deterministic: bool, seed: int, num_lanes: int,
                 device: str = "cpu", stop_threshold: float | None = None,
                 tuned_stop: bool = False, graph_rules: Mapping[str, Any] | None = None,
                 **rules: float | None) -> None:
        """``path``: a ``tsgm-train`` checkpoint, or a ``TSGMAgent`` already in memory (the
        training-time selection evaluates the module's own agent). ``tuned_stop``: the stop
        rule the checkpoint carries, if any (its selection's ``stop_threshold``, or the rules
        ``tsgm-release --stop-rule`` stored), for each rule given here as None (``stop_rule``
        records whether one was used). ``graph_rules``: graph rules over the ones the agent
        was trained with (:func:`~tsgm.models.checkpoint.with_graph_rules`, e.g.
        ``{"co_threshold": 0.5}``; a file path only). ``rules``: the other stop rules of
        :data:`STOP_RULES` (:func:`~tsgm.models.agent.choose_actions`), e.g.
        ``goal_sensor_threshold``: STOP also (or, alone, only) where the goal sensor's
        estimate reaches it."""
        import torch

        from tsgm.models.checkpoint import (
            STOP_RULE_KEY,
            agent_from_checkpoint,
            read_agent_checkpoint,
            with_graph_rules,
        )

        self.stop_rule = "config"
        if not isinstance(path, (str, Path)):
            if graph_rules:
                raise ValueError("graph_rules apply to a checkpoint file, not an agent in memory")
            self.agent = path
            device = str(path.device)
        elif not Path(path).is_file():
            raise FileNotFoundError(f"ckpt_path: no checkpoint at {path}")
        else:
            ckpt = with_graph_rules(read_agent_checkpoint(path, map_location=device),
                                    graph_rules or {}, path)
            self.agent = agent_from_checkpoint(ckpt, path).to(device).eval()
            tuned = ckpt.get(STOP_RULE_KEY)
            if tuned_stop and tuned is not None:  # what the call leaves None, the ckpt gives
                taken = {k: tuned[k] for k in STOP_RULES
                         if tuned.get(k) is not None and rules.get(k) is None}
                rules = {**rules, **taken}
                if stop_threshold is None or taken:
                    self.stop_rule = "tuned"
                if stop_threshold is None:
                    stop_threshold = tuned.get("stop_threshold")
        self.deterministic = deterministic
        self.stop_threshold = stop_threshold
        unknown = set(rules) - set(STOP_RULES)
        if unknown:
            raise TypeError(f"unknown stop rules {sorted(unknown)}: choose from "
                            f"{', '.join(STOP_RULES)}")
        self.rules = {name: rules.get(name) for name in STOP_RULES}
        check_rules_fit(self.agent, self.rules, path)
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.num_lanes = num_lanes
        self.state = None
        self.out = None
        self.localization = None  # AgentLocalization, made at the first act (needs N)

    def start(self, lanes: Sequence[int], indices: Sequence[int]) -> None:
        if self.localization is not None and len(lanes):
            self.localization.start(list(lanes))
        if self.state is None or not len(lanes):  # the first act starts every lane afresh
            return
        import torch

        mask = np.zeros(self.num_lanes, dtype=bool)
        mask[list(lanes)] = True
        with torch.inference_mode():  # the state was made under inference mode (act)
            self.state = self.agent.reset_state(self.state, mask)

    def act(self, obs: dict, oracle: OracleFn, positions: np.ndarray) -> np.ndarray:
        """``positions`` (B, 2): each lane's true position (NaN: an idle lane), for scoring
        localisation only; the agent never sees it."""
        import torch

        from tsgm.eval.localization import AgentLocalization

        with torch.inference_mode():  # evaluation never trains: no autograd bookkeeping
            actions, self.state, self.out = self.agent.act(
                obs, self.state, self.deterministic, generator=self.generator,
                stop_threshold=self.stop_threshold, **self.rules)
        graph, out = self.state.graph, self.out
        if graph is not None and out.image_attention is not None:
            if self.localization is None:
                self.localization = AgentLocalization(self.num_lanes, graph.image_mask.shape[-1])
            self.localization.record(out.events[:, 0], graph.current_node,
                                     out.image_attention[:, 0], np.nan_to_num(positions),
                                     ~np.isnan(positions).any(1))
        return actions.cpu().numpy()

    def episode_stats(self, lane: int) -> dict[str, Any]:
        """The finished episode's ``loc_*`` counts (none without a graph memory)."""
        return {} if self.localization is None else self.localization.row(lane)

    def lane_graph(self, lane: int):
        """``(graph of the lane (leading dim 1), its event, detection-feature fn)`` after the
        last act, None without a graph memory (figures)."""
        if self.state is None or self.state.graph is None:
            return None
        import torch

        enc = self.agent.graph_encoders
        dev = self.agent.device

        def object_features(obs: dict) -> Any:
            return enc.encode_objects(torch.as_tensor(obs["rgb"])[None].to(dev),
                                      torch.as_tensor(obs["det_boxes"])[None].to(dev),
                                      torch.as_tensor(obs["det_mask"])[None].bool().to(dev),
                                      torch.as_tensor(obs["depth"])[None].float().to(dev))

        return (self.state.graph[lane:lane + 1], int(self.out.events[lane, 0]),
                object_features if enc.has_objects else None)


def make_agent(cfg: DictConfig, num_lanes: int = 1):
    if cfg.agent == "oracle":
        return OracleAgent()
    if cfg.agent == "random":
        return RandomAgent(cfg.seed, num_lanes)
    if cfg.agent == "blind":
        return BlindAgent(cfg.blind_data, cfg.seed, num_lanes)
    if cfg.agent == "checkpoint":
        if not cfg.ckpt_path:
            raise ValueError("agent=checkpoint needs ckpt_path=<a tsgm-train .ckpt>")
        device = str(resolve_device(cfg.device))
        return CheckpointAgent(cfg.ckpt_path, cfg.deterministic, cfg.seed, num_lanes, device,
                               cfg.stop_threshold, cfg.tuned_stop,
                               OmegaConf.to_container(cfg.graph_rules),
                               **{name: cfg[name] for name in STOP_RULES})
    raise ValueError(f"agent={cfg.agent!r}: choose one of {', '.join(AGENTS)}")


# ----------------------------------------------------------------------------- episode loops


def _row(info: dict[str, Any], index: int) -> dict[str, Any]:
    return {k: info[k] for k in ROW_KEYS} | {"index": index}


def _lane_obs(obs: dict, lane: int) -> dict:
    return {k: v[lane] for k, v in obs.items()}


class _Figures:
    """Traces of the episodes to draw (``figures=N``: the first N this run evaluates)."""

    def __init__(self, cfg: DictConfig, episode_set, indices: Sequence[int], out: Path) -> None:
        self.indices = set(indices)
        self.episode_set = episode_set
        self.cfg = cfg
        self.out = out / "figures"
        self.houses: dict[int, Any] = {}
        self.traces: dict[int, Any] = {}  # lane -> EpisodeTrace
        self.files: list[str] = []

    def start(self, lane: int, index: int, info: dict) -> None:
        self.traces.pop(lane, None)
        if index not in self.indices:
            return
        from tsgm.eval.figures import EpisodeTrace

        ep = self.episode_set[index]
        if ep.house_seed not in self.houses:  # drawn here: the envs may live in other processes
            self.houses[ep.house_seed] = self.episode_set.house(ep.house_seed)
        trace = EpisodeTrace(index, ep, self.houses[ep.house_seed])
        trace.pose(info)
        self.traces[lane] = trace

    def acted(self, agent, lane: int, obs: dict) -> None:
        trace = self.traces.get(lane)
        graph = agent.lane_graph(lane) if trace is not None else None
        if graph is not None:
            s, event, features = graph
            trace.graph(s, event, lambda: features(obs), obs["det_instance_ids"])

    def stepped(self, lane: int, info: dict) -> None:
        if lane in self.traces:
            self.traces[lane].pose(info)

    def finish(self, agent, lane: int) -> None:
        trace = self.traces.pop(lane, None)
        if trace is None:
            return
        graph = agent.lane_graph(lane)
        trace.finish(None if graph is None else graph[0])
        name = _agent_name(self.cfg)
        self.files += [str(p) for p in trace.save(self.out, name, self.cfg.video,
                                                  self.cfg.video_every)]


STOP_PROFILE_BINS = (0.0, 0.5, 1.0, 2.0, 4.0, math.inf)  #: geodesic metres to the goal


class StopProfile:
    """A learned agent's p(STOP) and goal-sensor estimate s^ against the geodesic distance to
    the goal at the step it acted (bins :data:`STOP_PROFILE_BINS`): STOP should be likely
    within the 1 m success radius and rare beyond it, and s^ should follow. With the
    goal-similarity cue, also the mean cosine of frozen observation and goal (what
    ``goal_similarity_threshold`` / ``_gate`` are set against). Agents without outputs
    (oracle, random) record nothing."""

    def __init__(self) -> None:
        n = len(STOP_PROFILE_BINS) - 1
        self.steps = np.zeros(n, np.int64)
        self.p_stop = np.zeros(n)
        self.goal_sensor = np.zeros(n)
        self.stop_likely = np.zeros(n, np.int64)  # steps with p(STOP) >= 0.5
        self.similarity: np.ndarray | None = None  # sums of the cosine (agents with the cue)

    def add(self, agent: Any, distances: np.ndarray) -> None:
        out = getattr(agent, "out", None)
        if out is None:
            return
        p = out.logits[:, 0].float().softmax(-1)[:, 0].cpu().numpy()
        s = out.goal_sensor[:, 0].float().cpu().numpy()
        ok = np.isfinite(distances)
        b = np.digitize(distances[ok], STOP_PROFILE_BINS[1:-1])
        np.add.at(self.steps, b, 1)
        np.add.at(self.p_stop, b, p[ok])
        np.add.at(self.goal_sensor, b, s[ok])
        np.add.at(self.stop_likely, b, (p[ok] >= 0.5).astype(np.int64))
        if getattr(out, "goal_similarity", None) is not None:
            if self.similarity is None:
                self.similarity = np.zeros_like(self.p_stop)
            np.add.at(self.similarity, b, out.goal_similarity[:, 0].float().cpu().numpy()[ok])

    def summary(self) -> list[dict[str, Any]] | None:
        if not self.steps.any():
            return None
        edges = STOP_PROFILE_BINS
        return [{"distance": f"{edges[i]:g}-{edges[i + 1]:g} m", "steps": int(n),
                 "p_stop": float(self.p_stop[i] / n) if n else None,
                 "goal_sensor": float(self.goal_sensor[i] / n) if n else None,
                 "p_stop_at_least_half": float(self.stop_likely[i] / n) if n else None,
                 "goal_similarity": (float(self.similarity[i] / n)
                                     if n and self.similarity is not None else None)}
                for i, n in enumerate(self.steps)]


def stop_profile_figure(rows: list[dict[str, Any]], out_png: Path, title: str) -> Path:
    """Bars of mean p(STOP), s^ (and the goal similarity, where recorded) per distance bin,
    the 1 m success radius marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 2.8))
    x = np.arange(len(rows))
    series = [("p_stop", "mean p(STOP)"), ("goal_sensor", "mean goal sensor")]
    if any(r.get("goal_similarity") is not None for r in rows):
        series.append(("goal_similarity", "mean cos(observation, goal)"))
    width = 0.76 / len(series)
    for k, (key, label) in enumerate(series):
        ax.bar(x + (k - (len(series) - 1) / 2) * width, [r.get(key) or 0.0 for r in rows],
               width, label=label)
    ax.axvline(1.5, color="k", ls=":", lw=1)  # between the 0.5-1 and 1-2 m bins
    ax.set_xticks(x, [f"{r['distance']}\n({r['steps']})" for r in rows], fontsize=7)
    ax.set_ylim(0, 1)
    ax.set_xlabel("geodesic distance to the goal (steps)", fontsize=8)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def run_episode(env, agent, index: int, seed: int, figures: _Figures | None = None,
                profile: StopProfile | None = None) -> dict[str, Any]:
    """One episode in one env (``num_envs=1``)."""
    obs, info = env.reset(seed=seed, options={"episode_index": index})
    agent.start([0], [index])
    if figures is not None:
        figures.start(0, index, info)
    oracle = lambda: [env.unwrapped.oracle_action()]  # noqa: E731
    done = False
    while not done:
        action = int(agent.act(obs, oracle, np.array([info["agent_position"]]))[0])
        if profile is not None:
            profile.add(agent, np.array([info["distance_to_goal"]]))
        if figures is not None:
            figures.acted(agent, 0, obs)
        obs, _, term, trunc, info = env.step(action)
        done = term or trunc
        if figures is not None:
            figures.stepped(0, info)
    if figures is not None:
        figures.finish(agent, 0)
    return _row(info, index) | agent.episode_stats(0)


def run_vector(envs, agent, todo: Sequence[int], seed: int,
               on_row: Callable[[dict[str, Any]], None], figures: _Figures | None = None,
               profile: StopProfile | None = None) -> None:
    """The episodes ``todo`` over the lanes of ``envs`` (:func:`make_eval_vector_env`, at most
    ``len(todo)`` lanes): each lane takes the next unplayed episode when its own ends; the
    finished lanes are reset together (one ``reset_mask`` call) before the next step."""
    from tsgm.eval.vector import IDLE, lane_info

    B = envs.num_envs
    queue = deque(todo)
    playing = [queue.popleft() for _ in range(B)]
    obs, infos = envs.reset(seed=[seed + i for i in playing], options={"episode_index": playing})
    agent.start(range(B), playing)
    positions = np.full((B, 2), np.nan)  # each lane's true position; NaN: idle (scoring only)
    distances = np.full(B, np.nan)  # each lane's geodesic distance to its goal (profile only)
    for lane in range(B):
        positions[lane] = lane_info(infos, lane)["agent_position"]
        distances[lane] = lane_info(infos, lane)["distance_to_goal"]
    if figures is not None:
        for lane, index in enumerate(playing):
            figures.start(lane, index, lane_info(infos, lane))
    oracle = lambda: envs.call("oracle_action")  # noqa: E731
    while any(i != IDLE for i in playing):
        actions = agent.act(obs, oracle, positions)
        if profile is not None:
            profile.add(agent, distances)
        active = [lane for lane in range(B) if playing[lane] != IDLE]
        if figures is not None:
            for lane in active:
                figures.acted(agent, lane, _lane_obs(obs, lane))
        obs, _, term, trunc, infos = envs.step(actions)
        done = np.zeros(B, dtype=bool)
        for lane in active:
            info = lane_info(infos, lane)
            if figures is not None:
                figures.stepped(lane, info)
            positions[lane] = info["agent_position"]
            distances[lane] = info["distance_to_goal"]
            if term[lane] or trunc[lane]:
                on_row(_row(info, playing[lane]) | agent.episode_stats(lane))
                if figures is not None:
                    figures.finish(agent, lane)
                done[lane] = True
                playing[lane] = queue.popleft() if queue else IDLE
                positions[lane] = np.nan
                distances[lane] = np.nan
        if not done.any():
            continue
        seeds = [seed + playing[b] if done[b] and playing[b] != IDLE else None for b in range(B)]
        obs, infos = envs.reset(seed=seeds, options={"reset_mask": done,
                                                     "episode_index": list(playing)})
        started = [b for b in range(B) if done[b] and playing[b] != IDLE]
        agent.start(started, [playing[b] for b in started])
        for lane in started:
            positions[lane] = lane_info(infos, lane)["agent_position"]
            distances[lane] = lane_info(infos, lane)["distance_to_goal"]
        if figures is not None:
            for lane in started:
                figures.start(lane, playing[lane], lane_info(infos, lane))


def evaluate_in_memory(agent: Any, episodes: str, *, indices: Sequence[int] | None = None,
                       num_envs: int = 2, vector: str = "sync", seed: int = 0,
                       deterministic: bool = False, stop_threshold: float | None = None,
                       max_steps: int = 500, detector: str = "gt", sliding: bool = True,
                       **rules: float | None) -> list[dict[str, Any]]:
    """The rows of a ``TSGMAgent`` (in memory, any mode: it is switched to eval and back) on
    the episodes ``indices`` (None: all) of the set ``episodes``, exactly as ``tsgm-evaluate
    agent=checkpoint`` plays them (same seeds ``seed + index``, same loop); ``rules``: the
    stop rules of :data:`STOP_RULES`."""
    from tsgm.env.episodes import load_episode_set, resolve_episode_file
    from tsgm.eval.vector import make_eval_vector_env

    todo = list(range(len(load_episode_set(resolve_episode_file(episodes))))
                if indices is None else indices)
    num_envs = max(1, min(num_envs, len(todo)))
    was_training = agent.training
    agent.eval()
    rows: list[dict[str, Any]] = []
    envs = make_eval_vector_env(num_envs, vector, episodes=episodes, detector=detector,
                                max_steps=max_steps, sliding=sliding)
    try:
        player = CheckpointAgent(agent, deterministic, seed, num_envs,
                                 stop_threshold=stop_threshold, **rules)
        run_vector(envs, player, todo, seed, rows.append)
    finally:
        envs.close()
        agent.train(was_training)
    return sorted(rows, key=lambda r: r["index"])


# ----------------------------------------------------------------------------- tables


def _mean(rows: list[dict], key: str) -> float:
    """NaN over no rows (rows of a resumed run older than a measure lack its key)."""
    vals = [float(r[key]) for r in rows if key in r]
    return float(np.mean(vals)) if vals else float("nan")


def summarize(rows: list[dict]) -> dict[str, Any]:
    """Means per difficulty and overall, per path type x difficulty, per house."""
    def block(sel: Iterable[dict]) -> dict[str, float]:
        sel = list(sel)
        return {"episodes": len(sel), **{k: _mean(sel, k) for k in METRICS}}

    out: dict[str, Any] = {d: block(r for r in rows if r["difficulty"] == d)
                           for d in DIFFICULTIES}
    out["overall"] = block(rows)
    out["path_type"] = {t: {d: block(r for r in rows if r["difficulty"] == d
                                     and r["path_type"] == t) for d in (*DIFFICULTIES,)}
                        | {"overall": block(r for r in rows if r["path_type"] == t)}
                        for t in PATH_TYPES}
    out["house"] = {str(h): block(r for r in rows if r["house_seed"] == h)
                    for h in sorted({r["house_seed"] for r in rows})}
    return out


def _fmt_p(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def _pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{100 * x:.1f}"


#: a table cell: (block of the summary, e.g. ("easy",) or ("path_type", "curved", "hard"),
#: metric) -> its text
Cell = Callable[[tuple[str, ...], str], str]


def block_of(summary: dict[str, Any], path: tuple[str, ...]) -> dict[str, Any] | None:
    """The block at ``path`` (e.g. ``("path_type", "curved", "hard")``); None where a run's
    metrics lack it (the report reads metrics of every stage)."""
    for key in path:
        summary = summary.get(key) if isinstance(summary, dict) else None
    return summary


def tables(methods: Sequence[tuple[str, Cell]], episodes: Sequence[Any] | None = None,
           heading: str = "##") -> str:
    """The paper's Table 1 and Table 2 (success / SPL), one row per method (per path type);
    ``episodes``: a column of each method's episode count; ``heading``: the Markdown level."""
    cols = [*DIFFICULTIES, "overall"]
    count = [""] * len(methods) if episodes is None else [f" {n} |" for n in episodes]
    head = ("| Method |" + (" episodes |" if episodes is not None else "") + " "
            + " | ".join(f"{c.title()} Success | {c.title()} SPL" for c in cols) + " |")
    sep = "| --- |" + (" ---: |" if episodes is not None else "") + " ---: | ---: |" * len(cols)

    def cells(cell: Cell, prefix: tuple[str, ...]) -> str:
        return " | ".join(f"{cell((*prefix, c), 'success')} | {cell((*prefix, c), 'spl')}"
                          for c in cols)

    t1 = [head, sep, *(f"| {name} |{n} {cells(cell, ())} |"
                       for (name, cell), n in zip(methods, count, strict=True))]
    t2 = ["| Path type " + head, "| --- " + sep,
          *(f"| {t} | {name} |{n} {cells(cell, ('path_type', t))} |"
            for t in PATH_TYPES for (name, cell), n in zip(methods, count, strict=True))]
    return (f"{heading} Table 1 (success / SPL, %)\n\n" + "\n".join(t1) + "\n\n"
            f"{heading} Table 2 (straight / curved)\n\n" + "\n".join(t2) + "\n")


def markdown_tables(summary: dict[str, Any], name: str) -> str:
    return tables([(name, lambda path, m: _pct(block_of(summary, path)[m]))]) + \
        "\n" + outcome_table(summary)


def outcome_table(summary: dict[str, Any]) -> str:
    """Where the episodes ended, per difficulty: success beside *reached* (the path came within
    the success radius: a perfect stop rule's success), the closest and final distances, steps
    and collisions, so a stopping failure shows apart from a navigation failure."""
    cols = [*DIFFICULTIES, "overall"]

    def num(x: float, fmt: str) -> str:
        return "-" if not np.isfinite(x) else format(x, fmt)

    rows = [("success (%)", "success", _pct), ("reached the 1 m radius (%)", "reached", _pct),
            ("closest distance (m)", "closest_distance_to_goal", lambda x: num(x, ".2f")),
            ("final distance (m)", "distance_to_goal", lambda x: num(x, ".2f")),
            ("steps", "steps", lambda x: num(x, ".1f")),
            ("collisions", "collisions", lambda x: num(x, ".1f"))]
    lines = ["## Where the episodes ended", "",
             "| | " + " | ".join(c.title() for c in cols) + " |",
             "| --- |" + " ---: |" * len(cols)]
    lines += [f"| {label} | " + " | ".join(fmt(summary[c][key]) for c in cols) + " |"
              for label, key, fmt in rows]
    return "\n".join(lines) + "\n"


def localization_table(loc: dict[str, Any]) -> str:
    """The agent's localisation accuracies (``summarize_agent_localization``) as Markdown."""
    cols = [*DIFFICULTIES, "overall"]
    lines = ["## Localisation (%)", "",
             "| Chosen node | " + " | ".join(c.title() for c in cols) + " |",
             "| --- |" + " ---: |" * len(cols)]
    for key, label in (("attention", "highest attention (the paper's measure)"),
                       ("current_node", "graph builder's current node")):
        lines.append(f"| {label} | " + " | ".join(_pct(loc[key][c]) for c in cols) + " |")
    rev = loc.get("revisit")
    if rev:
        lines += ["", f"On the {rev['steps']} revisit steps (the agent back within "
                  f"{REVISIT_RADIUS} m of where it stood {REVISIT_MIN_AGE} or more steps "
                  "before): highest attention "
                  f"{_pct(rev['attention_correct'])}, current node "
                  f"{_pct(rev['current_node_correct'])}; chance: a random valid node "
                  f"{_pct(rev['random_node'])}, the newest node {_pct(rev['newest_node'])}."]
    lines += ["", f"A step is correct when the chosen image node is the one created closest to "
              f"the agent ({loc['steps']} scored steps). The paper (hard episodes): 68.2 with "
              "object nodes, 38.5 without."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- the stage


def _agent_name(cfg: DictConfig) -> str:
    return cfg.agent if cfg.agent != "checkpoint" else Path(cfg.ckpt_path).name


def _check(cfg: DictConfig) -> None:
    if cfg.agent not in AGENTS:
        raise ValueError(f"agent={cfg.agent!r}: choose one of {', '.join(AGENTS)}")
    if cfg.num_envs < 1:
        raise ValueError(f"num_envs={cfg.num_envs}: must be >= 1")
    if cfg.num_threads is not None and cfg.num_threads < 1:
        raise ValueError(f"num_threads={cfg.num_threads}: must be >= 1 (or null: torch's "
                         f"default)")
    if cfg.vector not in ("async", "sync"):
        raise ValueError(f"vector={cfg.vector!r}: choose 'async' or 'sync'")
    if cfg.figures < 0:
        raise ValueError(f"figures={cfg.figures}: must be >= 0 (episodes to draw)")
    if cfg.max_steps < 1:
        raise ValueError(f"max_steps={cfg.max_steps}: must be >= 1")
    if cfg.max_episodes is not None and cfg.max_episodes < 1:
        raise ValueError(f"max_episodes={cfg.max_episodes}: must be >= 1 (or null: all)")
    offs = {"stop_threshold": "STOP sampled like any action",
            **{k: off for k, (_, off) in STOP_RULES.items()}}
    for name, off in offs.items():
        tau = cfg[name]
        bounds = None if tau is None else rule_out_of_range(name, tau)
        if bounds:
            raise ValueError(f"{name}={tau}: must be in {bounds} (or null: {off})")


def _read_log(log: Path, episode_set) -> list[dict]:
    """The finished episodes of an earlier run into the same directory. A torn last line (the
    run was killed mid-write) is dropped and cut from the file, so new lines stay parseable."""
    rows: list[dict] = []
    if not log.exists():
        return rows
    lines = log.read_text().splitlines()
    for line in lines:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    if len(rows) < len(lines):
        log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    for r in rows:  # a run directory of another episode set must not be mixed in
        i = r["index"]
        if i >= len(episode_set) or episode_set[i].episode_id != r["episode_id"]:
            raise ValueError(f"{log}: episode {i} is {r['episode_id']!r}, not an episode of "
                             f"{episode_set.name} at that index: resume into a fresh "
                             "hydra.run.dir")
    return rows


# What an episode's outcome depends on, per agent (num_envs, vector, figures and max_episodes
# do not change it: see run_vector). A resumed run must match the finished rows on these.
_PLAYED_WITH_COMMON = ("agent", "episodes", "seed", "max_steps", "sliding", "max_stuck_steps",
                       "detector")
_PLAYED_WITH_AGENT = {
    "oracle": (), "random": (), "blind": ("blind_data",),
    "checkpoint": ("deterministic", "stop_threshold", "goal_sensor_threshold",
                   "goal_similarity_threshold", "goal_similarity_gate", "tuned_stop",
                   "graph_rules"),
}
PLAYED_WITH_FILE = "played_with.json"


def played_with(cfg: DictConfig) -> dict[str, Any]:
    """The settings the episodes of this run are played with; a checkpoint by its sha256, so a
    retrained ``last.ckpt`` at the same path counts as another agent."""
    from tsgm.data.shards import sha256_file

    plain = plain_config(cfg)
    sig = {k: plain[k] for k in _PLAYED_WITH_COMMON + _PLAYED_WITH_AGENT[cfg.agent]}
    if cfg.agent == "checkpoint":
        sig["ckpt_sha256"] = sha256_file(cfg.ckpt_path)
    return sig


def _check_resume(out: Path, sig: dict[str, Any], resuming: bool) -> None:
    """Refuse to mix episodes played with other settings into this run's tables; then record
    this run's settings. A run directory from before the record is taken as it is."""
    path = out / PLAYED_WITH_FILE
    if resuming and path.exists():
        old = json.loads(path.read_text())
        diff = [k for k in dict.fromkeys([*old, *sig]) if old.get(k) != sig.get(k)]
        if diff:
            shown = ", ".join(f"{k}: {old.get(k)!r} there, {sig.get(k)!r} now" for k in diff)
            raise ValueError(f"{path}: the finished episodes in {out / 'episodes.jsonl'} were "
                             f"played with other settings ({shown}): rerun with theirs to "
                             "resume, or evaluate into a fresh hydra.run.dir")
    path.write_text(json.dumps(sig, indent=1) + "\n")


def evaluate(cfg: DictConfig, out: Path) -> dict[str, Any]:
    import gymnasium as gym

    import tsgm.env  # noqa: F401
    from tsgm.env.episodes import load_episode_set, resolve_episode_file

    _check(cfg)
    if cfg.num_threads is not None:
        import torch

        torch.set_num_threads(int(cfg.num_threads))
    episode_set = load_episode_set(resolve_episode_file(cfg.episodes))
    n = len(episode_set)
    indices = list(range(n if cfg.max_episodes is None else min(n, cfg.max_episodes)))
    log = out / "episodes.jsonl"
    done_rows = _read_log(log, episode_set)
    finished = {r["index"] for r in done_rows}
    todo = [i for i in indices if i not in finished]
    num_envs = max(1, min(cfg.num_envs, len(todo)))
    agent = make_agent(cfg, num_envs)  # a missing or unreadable checkpoint fails here
    _check_resume(out, played_with(cfg), resuming=bool(done_rows))
    figures = _Figures(cfg, episode_set, todo[:cfg.figures], out) if cfg.figures else None
    env_kwargs = {"episodes": cfg.episodes, "detector": cfg.detector,
                  "max_steps": cfg.max_steps, "sliding": cfg.sliding,
                  "max_stuck_steps": cfg.max_stuck_steps}
    from tqdm import tqdm

    profile = StopProfile()
    t0 = time.perf_counter()
    rows = [r for r in done_rows if r["index"] in set(indices)]
    played = 0
    with log.open("a") as f, tqdm(total=len(indices), initial=len(indices) - len(todo),
                                  disable=not cfg.progress, unit="ep") as bar:
        def on_row(row: dict[str, Any]) -> None:
            nonlocal played
            f.write(json.dumps(row) + "\n")
            f.flush()
            rows.append(row)
            played += 1
            bar.update(1)
            rate = played / max(time.perf_counter() - t0, 1e-9) * 60
            bar.set_postfix(ep_per_min=f"{rate:.1f}")

        if todo and num_envs == 1:
            env = gym.make("tsgm/ImageGoalNav-v0", **env_kwargs)
            try:
                for i in todo:
                    on_row(run_episode(env, agent, i, cfg.seed + i, figures, profile))
            finally:
                env.close()
        elif todo:
            from tsgm.eval.vector import make_eval_vector_env

            envs = make_eval_vector_env(num_envs, cfg.vector, **env_kwargs)
            try:
                run_vector(envs, agent, todo, cfg.seed, on_row, figures, profile)
            finally:
                envs.close()
    elapsed = time.perf_counter() - t0
    rows.sort(key=lambda r: r["index"])
    summary = summarize(rows)
    localization = summarize_agent_localization(rows)
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        w.writeheader()
        w.writerows(rows)
    name = _agent_name(cfg)
    page = f"# {name} on {cfg.episodes} ({len(rows)} episodes)\n\n"
    if cfg.graph_rules:
        page += f"Graph rules over the checkpoint's: {dict(cfg.graph_rules)}.\n\n"
    page += markdown_tables(summary, name)
    if localization is not None:
        page += "\n" + localization_table(localization)
    stop_rows = profile.summary()  # this run's played steps (a resumed run: its new ones)
    if stop_rows is not None:
        stop_profile_figure(stop_rows, out / "stop_profile.png", f"{name}: STOP by distance")
        page += "\n## p(STOP) and the goal sensor by distance to the goal\n\n" + "\n".join(
            ["| distance | steps | mean p(STOP) | p(STOP) >= 0.5 | mean goal sensor | "
             "mean cos(observation, goal) |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"]
            + [f"| {r['distance']} | {r['steps']} | {_fmt_p(r['p_stop'])} | "
               f"{_fmt_p(r['p_stop_at_least_half'])} | {_fmt_p(r['goal_sensor'])} | "
               f"{_fmt_p(r['goal_similarity'])} |"
               for r in stop_rows]) + "\n\n![](stop_profile.png)\n"
    (out / "results.md").write_text(page)
    return {"agent": cfg.agent, "name": name, "episodes": len(rows), "resumed": len(finished),
            "evaluated": len(todo), "num_envs": num_envs,
            "episodes_per_minute": len(todo) / max(elapsed, 1e-9) * 60,
            "figures": [] if figures is None else figures.files, **summary,
            **({} if localization is None else {"localization": localization}),
            "stop_profile": stop_rows,
            "stop_threshold": getattr(agent, "stop_threshold", None),
            **{name: getattr(agent, "rules", {}).get(name) for name in STOP_RULES},
            "stop_rule": getattr(agent, "stop_rule", None),
            "graph_rules": dict(cfg.graph_rules), "config": plain_config(cfg)}


@stage_main("evaluate")
def main(cfg: DictConfig) -> dict[str, Any]:
    from tsgm.utils import write_metrics

    out = run_dir()
    if cfg.localization:
        from tsgm.eval.localization import localization_experiment

        metrics = localization_experiment(cfg, out, lambda: make_agent(cfg, num_lanes=1))
        write_metrics(out, metrics)
        loc = metrics["localization"]
        print(f"localisation on {cfg.episodes} ({metrics['episodes']} episodes): with object "
              f"nodes {_pct(loc['objects']['accuracy'])} %, without "
              f"{_pct(loc['no_objects']['accuracy'])} %; wrote {out}/localization.md")
        return metrics
    metrics = evaluate(cfg, out)
    write_metrics(out, metrics)
    o = metrics["overall"]
    print(f"{metrics['name']} on {cfg.episodes}: {metrics['episodes']} episodes, success "
          f"{_pct(o['success'])} %, SPL {_pct(o['spl'])} %; wrote {out}/results.md")
    return metrics


__all__ = ["EvaluateConfig", "evaluate", "evaluate_in_memory", "main", "markdown_tables",
           "run_episode", "run_vector",
           "summarize", "tables"]
