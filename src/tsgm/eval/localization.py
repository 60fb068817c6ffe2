"""The appendix's localisation experiment (``tsgm-evaluate localization=true``).

"Object helps localization": the oracle drives each episode of the set while the graph memory
is built along it from the frozen encoders, twice on the same observations:

* ``objects`` (TSGM): image nodes and object nodes; a place is recognised only if the
  cosine of the image features passes τ_i *and* the CO gate (shared objects) passes;
* ``no_objects`` (image similarity only, as VGM): the builder gets no detections and
  ``empty_co_passes=True``, so localisation is by τ_i alone (what ``TSGMAgent`` does for
  ``memory.objects=false``).

A step is localised correctly when the builder's current node is the valid image node created
closest to the agent (:mod:`tsgm.memory.localization`). The paper: 38.5 % without object nodes,
68.2 % with (with the attention's top node as the chosen one; here the builder's current node,
as the oracle has no attention). Encoders: the training-free descriptors (fitted on training
houses, as ``tsgm-draw-graph`` does) or ``graph.encoder=checkpoint`` with ``image_checkpoint`` /
``object_checkpoint``.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tsgm.memory.graph import GraphConfig

#: a revisit (tsgm.memory.RevisitDetector): back within this many metres of a place stood on at
#: least REVISIT_MIN_AGE steps earlier (20 steps: more than a half turn in place, 18 turns of
#: 10 degrees, so turning on the spot is not a revisit)
REVISIT_RADIUS = 0.5
REVISIT_MIN_AGE = 20

__all__ = ["VARIANTS", "AgentLocalization", "LocalizationGraphConfig", "localization_experiment",
           "run_localization", "summarize_agent_localization", "with_return_trips"]

VARIANTS = ("objects", "no_objects")
#: a wrong revisit step by what the builder did there: stayed at its current node (the view
#: passed tau_i against it, no node passed the localisation test), localised to another node
#: that was not the closest, or made a node (full memory: dropped) that is not the closest
WRONG_REVISIT_KINDS = ("stay", "localized", "new")
_DIFFICULTIES = ("easy", "medium", "hard")


@dataclass
class LocalizationGraphConfig(GraphConfig):
    """``graph:`` of conf/evaluate.yaml: encoders and the graph builder's rules (GraphConfig's
    fields and defaults) of the experiment."""

    encoder: str = "descriptor"  # descriptor | checkpoint
    image_checkpoint: str | None = None
    object_checkpoint: str | None = None
    fit_poses: int = 120  # descriptor: training-house panoramas its mean spectrum is fitted on
    return_trip: bool = False  # the oracle also walks back to the start, keeping the graph
    #: revisit steps (scored apart, with chance baselines): back within revisit_radius m of
    #: where the agent stood at least revisit_min_age steps earlier
    revisit_radius: float = REVISIT_RADIUS
    revisit_min_age: int = REVISIT_MIN_AGE


class AgentLocalization:
    """The paper's localisation measure for a trained agent, per lane of an evaluation.

    After every ``act``: the image node with the highest attention of the current observation
    (``AgentOutput.image_attention``, "the agent draws the best image memory given the current
    observation") and the graph builder's current node are each scored against the valid image
    node created closest to the agent (:class:`~tsgm.memory.NodePositionRecorder`; positions
    are the env's, for scoring only). ``row(lane)`` gives the episode's counts (the
    ``loc_*`` columns of ``results.csv``); :func:`summarize_agent_localization` the accuracies.
    """

    def __init__(self, num_lanes: int, max_image_nodes: int,
                 revisit_radius: float = REVISIT_RADIUS,
                 revisit_min_age: int = REVISIT_MIN_AGE) -> None:
        from tsgm.memory import NodePositionRecorder, RevisitDetector

        self.recorder = NodePositionRecorder(num_lanes, max_image_nodes, position_dim=2)
        self.revisits = RevisitDetector(num_lanes, revisit_radius, revisit_min_age)
        # per lane: attention correct, current node correct, evaluable steps; on revisit
        # steps: attention, current node, a random valid node (expected), the newest node,
        # revisit steps
        self.counts = np.zeros((num_lanes, 8), dtype=np.float64)

    def start(self, lanes: list[int] | range) -> None:
        import torch

        mask = torch.zeros(self.counts.shape[0], dtype=torch.bool)
        mask[list(lanes)] = True
        self.recorder.reset(mask)
        self.revisits.reset(list(lanes))
        self.counts[list(lanes)] = 0

    def record(self, events: Any, current_node: Any, attention: Any, positions: Any,
               active: Any) -> None:
        """One step: ``events`` / ``current_node`` (B,) of the step's graph update,
        ``attention`` (B, n) over its image nodes, ``positions`` (B, 2), ``active`` (B,)
        bool (idle lanes are not scored)."""
        import torch

        active = torch.as_tensor(np.asarray(active, dtype=bool))
        events = torch.where(active, events.cpu(), 0)  # 0 = INACTIVE: no node recorded
        pos = torch.as_tensor(np.asarray(positions, dtype=np.float64))
        node = current_node.cpu()
        self.recorder.record(events, node, pos)
        w = attention.float().cpu()
        top = w.argmax(-1)
        top = torch.where(w.amax(-1) > 0, top, -1)  # all weight on the null token: none chosen
        att_ok, evaluable = self.recorder.correct(top, pos)
        node_ok, _ = self.recorder.correct(node, pos)
        scored = (evaluable & active).numpy()
        self.counts[:, 0] += (att_ok.numpy() & scored)
        self.counts[:, 1] += (node_ok.numpy() & scored)
        self.counts[:, 2] += scored
        revisit = (self.revisits.step(pos, active).numpy() & scored)
        random, newest = self.recorder.chance(pos)
        self.counts[:, 3] += att_ok.numpy() & revisit
        self.counts[:, 4] += node_ok.numpy() & revisit
        self.counts[:, 5] += np.where(revisit, random.numpy(), 0.0)
        self.counts[:, 6] += newest.numpy() & revisit
        self.counts[:, 7] += revisit

    def row(self, lane: int) -> dict[str, int | float]:
        c = self.counts[lane]
        return {"loc_attention_correct": int(c[0]), "loc_current_node_correct": int(c[1]),
                "loc_steps": int(c[2]), "loc_revisit_attention_correct": int(c[3]),
                "loc_revisit_current_node_correct": int(c[4]),
                "loc_revisit_random_node": float(c[5]), "loc_revisit_newest_node": int(c[6]),
                "loc_revisit_steps": int(c[7])}


def summarize_agent_localization(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Accuracy of the attention's top node and of the builder's current node over all scored
    steps, per difficulty and overall; None when the rows have no ``loc_*`` columns (agents
    without a graph memory, the bounds)."""
    rows = [r for r in rows if "loc_steps" in r]
    if not rows:
        return None

    def acc(sel: list[dict[str, Any]], key: str, steps: str = "loc_steps") -> float:
        n = sum(r.get(steps, 0) for r in sel)
        return sum(r.get(key, 0) for r in sel) / n if n else float("nan")

    out: dict[str, Any] = {}
    for name, key in (("attention", "loc_attention_correct"),
                      ("current_node", "loc_current_node_correct")):
        out[name] = {d: acc([r for r in rows if r["difficulty"] == d], key)
                     for d in _DIFFICULTIES} | {"overall": acc(rows, key)}
    out["steps"] = sum(r["loc_steps"] for r in rows)
    # revisit steps only (the agent back at a place it stood on), beside the chance choices
    out["revisit"] = {name: acc(rows, f"loc_revisit_{name}", "loc_revisit_steps")
                      for name in ("attention_correct", "current_node_correct", "random_node",
                                   "newest_node")}
    out["revisit"]["steps"] = sum(r.get("loc_revisit_steps", 0) for r in rows)
    return out


def _builders(g: Any) -> dict[str, Any]:
    from tsgm.memory import GraphBuilder

    rules = GraphConfig.from_node(g)
    return {"objects": GraphBuilder(1, rules),
            # as TSGMAgent for objects=False: CO is undefined, localise on images alone
            "no_objects": GraphBuilder(1, rules, max_object_nodes=1, empty_co_passes=True)}


def with_return_trips(episode_set):
    """The set followed by each episode reversed (goal pose -> start), so that episode ``i``
    and ``n + i`` are a round trip: the way back passes the places of the way out."""
    from dataclasses import replace

    back = [replace(e, episode_id=f"{e.episode_id}-back", start_position=e.goal_position,
                    start_heading=e.goal_heading, goal_position=e.start_position,
                    goal_heading=e.start_heading) for e in episode_set.episodes]
    return replace(episode_set, name=f"{episode_set.name}+return",
                   episodes=(*episode_set.episodes, *back))


def run_localization(env, image_fn, object_fn, indices: list[int], graph: Any, seed: int,
                     progress: bool = False, return_trip: bool = False,
                     driver: Any = None) -> list[dict[str, Any]]:
    """Per episode of ``indices``: steps, and per variant the correct / evaluable step counts,
    the re-localisations (steps that moved the current node to an *older* node: where
    recognising a place matters) and how many were correct, and the final node counts.
    ``env`` is a ``tsgm/ImageGoalNav-v0`` of the set (of :func:`with_return_trips` of it with
    ``return_trip``: the graph is kept from the way out to the way back);
    ``image_fn(rgb, depth) -> (1, Di)``, ``object_fn(rgb, boxes, mask) -> (1, K, Do)``.
    ``driver``: who walks, the oracle when None, else a one-lane
    :class:`~tsgm.eval.evaluate.CheckpointAgent` (``start``, ``act``, ``episode_stats``):
    both graphs are then built along the trained agent's own, wandering trajectory, and its
    own localisation measure (attention, current node) goes into the row too."""
    import torch
    from tqdm import tqdm

    from tsgm.memory import GraphEvent, NodePositionRecorder, RevisitDetector

    builders = _builders(graph)
    # the builder's event -> its column among the wrong revisit kinds
    wrong_kind = {int(e): WRONG_REVISIT_KINDS.index(k) for e, k in (
        (GraphEvent.STAY, "stay"), (GraphEvent.LOCALIZED, "localized"),
        (GraphEvent.NEW_NODE, "new"), (GraphEvent.DROPPED, "new"))}
    recorders = {v: NodePositionRecorder(1, graph.max_image_nodes, position_dim=2)
                 for v in VARIANTS}
    revisits = RevisitDetector(1, graph.revisit_radius, graph.revisit_min_age)
    n = len(env.unwrapped.episode_set) // (2 if return_trip else 1)
    rows = []
    for i in tqdm(indices, disable=not progress, unit="ep"):
        for v in VARIANTS:
            builders[v].reset()
            recorders[v].reset()
        revisits.reset()
        # correct, evaluable, re-localised, re-localised correctly; on revisit steps: correct,
        # a random node's expected correctness, the newest node correct, and the wrong ones
        # by what the builder did (stayed, localised to a wrong node, made a node)
        counts = {v: [0, 0, 0, 0, 0, 0.0, 0, 0, 0, 0] for v in VARIANTS}
        current = dict.fromkeys(VARIANTS, -1)
        steps = revisit_steps = 0
        for leg in ([i, n + i] if return_trip else [i]):
            obs, info = env.reset(seed=seed + i, options={"episode_index": leg})
            if driver is not None:
                driver.start([0], [leg])
            done = False
            while True:  # the last observation (at the goal) is localised too
                t = {k: torch.as_tensor(obs[k])[None] for k in
                     ("rgb", "depth", "det_boxes", "det_categories", "det_scores", "det_mask")}
                mask = t["det_mask"].bool()
                img = image_fn(t["rgb"], t["depth"])
                objf = object_fn(t["rgb"], t["det_boxes"], mask, depth=t["depth"])
                pos = torch.tensor([info["agent_position"]], dtype=torch.float64)
                revisit = bool(revisits.step(pos)[0])
                revisit_steps += revisit
                for v in VARIANTS:
                    b = builders[v]
                    if v == "objects":
                        ev = b.update(img, objf, t["det_categories"], t["det_scores"], mask)
                    else:  # no detections reach the builder: one always-masked slot
                        ev = b.update(img, objf[:, :1], t["det_categories"][:, :1],
                                      t["det_scores"][:, :1], torch.zeros_like(mask[:, :1]))
                    node = b.state.current_node
                    recorders[v].record(ev, node, pos)
                    correct, evaluable = recorders[v].correct(node, pos)
                    ok = bool(correct[0] & evaluable[0])
                    c = counts[v]
                    c[0] += ok
                    c[1] += bool(evaluable[0])
                    if int(ev[0]) == int(GraphEvent.LOCALIZED) and int(node[0]) != current[v]:
                        c[2] += 1
                        c[3] += ok
                    if revisit:
                        random, newest = recorders[v].chance(pos)
                        c[4] += ok
                        c[5] += float(random[0])
                        c[6] += bool(newest[0])
                        if not ok:
                            c[7 + wrong_kind[int(ev[0])]] += 1
                    current[v] = int(node[0])
                if done:
                    break
                action = (env.unwrapped.oracle_action() if driver is None else int(
                    driver.act(obs, None, np.asarray([info["agent_position"]]))[0]))
                obs, _, term, trunc, info = env.step(action)
                done = term or trunc
            steps += info["steps"]
        ep = env.unwrapped.episode_set[i]
        row: dict[str, Any] = {"index": i, "episode_id": ep.episode_id,
                               "difficulty": ep.difficulty, "steps": steps,
                               "revisit_steps": revisit_steps}
        if driver is not None:
            row |= {"success": bool(info["success"]), **driver.episode_stats(0)}
        for v in VARIANTS:
            s = builders[v].state
            c = counts[v]
            row |= {f"{v}_correct": c[0], f"{v}_evaluable": c[1],
                    f"{v}_accuracy": c[0] / c[1] if c[1] else float("nan"),
                    f"{v}_relocalized": c[2], f"{v}_relocalized_correct": c[3],
                    f"{v}_revisit_correct": c[4], f"{v}_revisit_random": c[5],
                    f"{v}_revisit_newest": c[6],
                    **{f"{v}_revisit_wrong_{name}": c[7 + k]
                       for k, name in enumerate(WRONG_REVISIT_KINDS)},
                    f"{v}_image_nodes": int(s.num_image_nodes[0]),
                    f"{v}_object_nodes": int(s.num_object_nodes[0]) if v == "objects" else 0}
        rows.append(row)
    return rows


def summarize_localization(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per variant: accuracy over all evaluable steps (and per difficulty), the mean of the
    per-episode accuracies, mean node counts."""
    out: dict[str, Any] = {}
    for v in VARIANTS:
        def acc(sel: list[dict], v: str = v) -> float:
            e = sum(r[f"{v}_evaluable"] for r in sel)
            return sum(r[f"{v}_correct"] for r in sel) / e if e else float("nan")

        reloc = sum(r[f"{v}_relocalized"] for r in rows)
        rev = sum(r["revisit_steps"] for r in rows)

        def on_revisits(key: str, v: str = v, rev: int = rev) -> float:
            return sum(r[f"{v}_revisit_{key}"] for r in rows) / rev if rev else float("nan")

        out[v] = {"accuracy": acc(rows),
                  "episode_mean_accuracy": float(np.nanmean([r[f"{v}_accuracy"] for r in rows])),
                  **{d: acc([r for r in rows if r["difficulty"] == d]) for d in _DIFFICULTIES},
                  "image_nodes": float(np.mean([r[f"{v}_image_nodes"] for r in rows])),
                  "object_nodes": float(np.mean([r[f"{v}_object_nodes"] for r in rows])),
                  "steps": sum(r[f"{v}_evaluable"] for r in rows),
                  "relocalized": reloc, "relocalized_accuracy":
                      sum(r[f"{v}_relocalized_correct"] for r in rows) / reloc if reloc
                      else float("nan"),
                  "revisit_steps": rev, "revisit_accuracy": on_revisits("correct"),
                  "revisit_random_node": on_revisits("random"),
                  "revisit_newest_node": on_revisits("newest"),
                  **{f"revisit_wrong_{k}": on_revisits(f"wrong_{k}") for k in WRONG_REVISIT_KINDS}}
    return out


def localization_markdown(summary: dict[str, Any], title: str) -> str:
    def pct(x: float) -> str:
        return "-" if not np.isfinite(x) else f"{100 * x:.1f}"

    names = {"objects": "with object nodes (TSGM)", "no_objects": "without (image only, VGM)"}
    paper = {"objects": "68.2", "no_objects": "38.5"}
    lines = [f"# {title}", "",
             "| Graph | Easy | Medium | Hard | Overall | Paper | Re-localisations (correct %) "
             "| Image nodes | Object nodes |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for v in VARIANTS:
        s = summary[v]
        lines.append(f"| {names[v]} | {pct(s['easy'])} | {pct(s['medium'])} | {pct(s['hard'])} "
                     f"| {pct(s['accuracy'])} | {paper[v]} | {s['relocalized']} "
                     f"({pct(s['relocalized_accuracy'])}) | {s['image_nodes']:.1f} "
                     f"| {s['object_nodes']:.1f} |")
    rev = summary[VARIANTS[0]]["revisit_steps"]
    lines += ["", f"On the {rev} revisit steps (back within the revisit radius of a place "
              "stood on at least the minimum age earlier; the same steps for both graphs):", "",
              "| Graph | Current node | Random valid node (expected) | Newest node "
              "| Wrong: stayed | Wrong: localised elsewhere | Wrong: new node |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for v in VARIANTS:
        s = summary[v]
        wrong = " | ".join(pct(s[f"revisit_wrong_{k}"]) for k in WRONG_REVISIT_KINDS)
        lines.append(f"| {names[v]} | {pct(s['revisit_accuracy'])} | "
                     f"{pct(s['revisit_random_node'])} | {pct(s['revisit_newest_node'])} "
                     f"| {wrong} |")
    lines += ["", "Localisation accuracy (%): steps whose current node is the image node created "
              "closest to the agent, over all steps of the walked episodes. Re-localisations: "
              "steps that moved the current node to an older node (place recognition), and the "
              "share of them that picked the closest node. Node counts: means per episode, at "
              "its end. Revisits: only the steps where a place is being recognised; on the "
              "others the newest node is trivially the closest."]
    return "\n".join(lines) + "\n"


def localization_experiment(cfg: Any, out: Path,
                            make_driver: Callable[[], Any] | None = None) -> dict[str, Any]:
    """The stage's ``localization=true`` mode: ``localization.csv`` (per episode),
    ``localization.md``; returns the metrics (written to metrics.json by the stage).
    ``make_driver``: with ``agent=checkpoint``, builds the trained agent that drives (the
    evaluator's one lane :class:`~tsgm.eval.evaluate.CheckpointAgent`)."""
    import gymnasium as gym
    import torch

    import tsgm.env  # noqa: F401
    from tsgm.config import plain_config
    from tsgm.env.episodes import load_episode_set, resolve_episode_file
    from tsgm.models.graph_encoders import graph_encoders

    if cfg.agent not in ("oracle", "checkpoint"):
        raise ValueError(f"localization=true is driven by the oracle or a trained agent; "
                         f"agent={cfg.agent!r} is not used (agent=oracle or agent=checkpoint "
                         "ckpt_path=...)")
    if cfg.agent == "checkpoint" and cfg.graph.return_trip:
        raise ValueError("graph.return_trip=true walks the oracle back along its way out; a "
                         "trained agent (agent=checkpoint) revisits places on its own: set "
                         "graph.return_trip=false")
    g = cfg.graph
    if g.encoder not in ("descriptor", "checkpoint"):
        raise ValueError(f"graph.encoder={g.encoder!r}: choose 'descriptor' or 'checkpoint'")
    if g.encoder == "checkpoint" and not g.image_checkpoint:
        raise ValueError("graph.encoder=checkpoint needs graph.image_checkpoint (and "
                         "graph.object_checkpoint unless the image checkpoint is a shared "
                         "backbone)")
    t0 = time.perf_counter()
    image_fn, object_fn = graph_encoders(g.encoder, g.image_checkpoint, g.object_checkpoint,
                                         g.fit_poses, cfg.seed)
    episode_set = load_episode_set(resolve_episode_file(cfg.episodes))
    n = len(episode_set)
    indices = list(range(n if cfg.max_episodes is None else min(n, cfg.max_episodes)))
    driver = None
    if cfg.agent == "checkpoint":
        if make_driver is None:
            raise ValueError("agent=checkpoint: localization_experiment needs make_driver")
        driver = make_driver()
    env = gym.make("tsgm/ImageGoalNav-v0", detector=cfg.detector, max_steps=cfg.max_steps,
                   episodes=with_return_trips(episode_set) if g.return_trip else episode_set)
    try:
        with torch.inference_mode():
            rows = run_localization(env, image_fn, object_fn, indices, g, cfg.seed,
                                    cfg.progress, g.return_trip, driver)
    finally:
        env.close()
    summary = summarize_localization(rows)
    with (out / "localization.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    who = "oracle" if driver is None else f"agent {Path(cfg.ckpt_path).name}"
    title = (f"Localisation, {who} on {cfg.episodes} ({len(rows)} episodes"
             f"{', there and back' if g.return_trip else ''}), {g.encoder} encoders")
    (out / "localization.md").write_text(localization_markdown(summary, title))
    extra: dict[str, Any] = {}
    if driver is not None:
        extra = {"driver": str(cfg.ckpt_path),
                 "success": float(np.mean([r["success"] for r in rows])),
                 "agent_localization": summarize_agent_localization(rows)}
    return {"mode": "localization", "episodes": len(rows), "localization": summary, **extra,
            "seconds": time.perf_counter() - t0,
            "config": plain_config(cfg)}
