"""Thin entry points, one per stage (``tsgm-<stage>``), each a Hydra app over ``conf/<stage>.yaml``.

Stage implementations live in their own modules, imported lazily (so ``tsgm-explore`` does not
pay for torch-heavy imports it does not need); see tsgm.config for the conventions.
"""

from __future__ import annotations


def explore() -> None:
    """tsgm-explore: render a house, run the oracle, maps + panoramas."""
    from tsgm.viz.explore import main

    main()


def draw_graph() -> None:
    """tsgm-draw-graph: the graph memory along an oracle episode, PNG + GIF."""
    from tsgm.viz.draw_graph import main

    main()


def pretrain_object() -> None:
    """tsgm-pretrain-object: object encoder with Supervised Contrastive learning."""
    from tsgm.train.pretrain_object import main

    main()


def pretrain_image() -> None:
    """tsgm-pretrain-image: unsupervised image-similarity encoder (PCL-style)."""
    from tsgm.train.pretrain_image import main

    main()


def train() -> None:
    """tsgm-train: behaviour cloning of the TSGM agent (or a baseline) on collected data."""
    from tsgm.train.bc import main

    main()


def finetune() -> None:
    """tsgm-finetune: recurrent PPO fine-tuning from a BC checkpoint (or from scratch)."""
    from tsgm.rl.ppo import main

    main()


def pipeline() -> None:
    """tsgm-pipeline: collect -> pretrain -> BC -> PPO -> evaluate -> report, one command."""
    from tsgm.pipeline import main

    main()


def report() -> None:
    """tsgm-report: the tables and figures of a set of runs on one Markdown page."""
    from tsgm.viz.report import main

    main()


def evaluate() -> None:
    """tsgm-evaluate: an agent (oracle | random | checkpoint) on a fixed episode set."""
    from tsgm.eval.evaluate import main

    main()


def collect() -> None:
    """tsgm-collect: oracle trajectories in the training houses, as shards + manifest."""
    from tsgm.data.collect import main

    main()
