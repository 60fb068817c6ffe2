"""Reinforcement-learning fine-tuning (paper Section 3.6, Appendix A): ``tsgm-finetune``, a
recurrent PPO loop over vectorised envs that starts from a BC checkpoint (or from scratch).

- :mod:`tsgm.rl.envs`: the vector env of training houses;
- :mod:`tsgm.rl.storage`: the rollout buffer (observations, actions, recurrent starts);
- :mod:`tsgm.rl.ppo`: the actor-critic, GAE, the PPO update and the stage itself.
"""
